"""The fused kernel path against the XLA path, on the same seeds: do they agree, how fast is each.

    python -m benchmarks.kernel --out DIR [--same SETS,TRIALS] [--runs 300,30000,...]
                                [--blocks 32,64,128] [--variant-runs 300,30000]
                                [--fig3 SETS,TRIALS]

* ``same``: ``train_capture`` with ``run.backend`` xla and pallas on the same config and seed
  (references included): how many (set, run, trial) successes differ, the first trial where a
  run's successes part, and the largest table difference. On a CPU the pallas path is the
  interpreted kernel; on a GPU the Triton kernel.
* ``scaling``: learner steps/s of the kernel path at each run count (learners only; compile time
  apart; median of timed calls after a warm-up, each ended by ``block_until_ready``), with each
  GPU program owning ``block`` runs; at the ``--variant-runs`` counts also the kernel's
  variants (:data:`KERNEL_VARIANTS`: each step's draws loaded in that step instead of a step
  ahead; the draws laid out lane by lane, with 128 or 4 runs per program); and the XLA path at
  the same sizes (``--xla-runs``).
* ``fig3``: the paper-scale train call on each path (compile and run apart).
* ``compile_split``: where a chunk's compile goes: the random draws alone, then each path's
  whole chunk function, lowering and XLA's compile apart.

Writes ``DIR/kernel.json``; prints one JSON line per measurement.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from jaxattn import config as C
from jaxattn.draws import chunk_draws, set_keys
from jaxattn.runs import build_capture, train_capture
from jaxattn.train import FAST_CPU_COMPILE

from . import error_text
from .capture import build, throughput


def same_numbers(sets: int, trials: int, chunk: int = 1000, seed: int = 0) -> dict:
    """Both paths on one config: differing successes, first diverging trial, table difference."""
    cfg = C.CaptureExperiment(
        run=C.RunConfig(sets=sets, trials=trials, seed=seed, chunk=min(chunk, trials)),
        checkpoint=C.CheckpointConfig(trials=(trials,)),
    )
    out = {"sets": sets, "trials": trials}
    res = {}
    for backend in ("xla", "pallas"):
        t0 = time.perf_counter()
        r = train_capture(C.set_field(cfg, "run.backend", backend))
        out[backend] = {"wall_s": time.perf_counter() - t0, "compile_s": r.compile_s,
                        "run_s": r.run_s, "ran": r.chunk_backend}  # fmt: skip
        res[backend] = r
    a, b = res["xla"], res["pallas"]
    differ = a.success != b.success  # [W, S, R, T]
    runs_differ = differ.any(axis=-1)
    first = np.where(differ.any(axis=(0, 1, 2)))[0]
    out["names"] = list(a.run_names)
    out["trials_differ"] = int(differ.sum())
    out["trials_total"] = int(differ.size)
    out["runs_differ"] = int(runs_differ.sum())
    out["runs_total"] = int(runs_differ.size)
    out["first_differing_trial"] = int(first[0]) if first.size else None
    out["runs_differ_by_name"] = dict(
        zip(a.run_names, map(int, runs_differ.sum(axis=(0, 1))), strict=True)
    )
    pairs = list(zip(a.tables, b.tables, strict=True))
    out["table_max_abs_diff"] = [float(np.abs(x - y).max()) for x, y in pairs]
    out["tables_bit_equal"] = [bool(np.array_equal(x, y)) for x, y in pairs]
    window = min(2000, trials)
    out["final_success"] = {
        k: dict(zip(a.run_names, map(float, r.success[0, :, :, -window:].mean(axis=(0, 2))),
                    strict=True))
        for k, r in res.items()
    }  # fmt: skip
    return out


def sigma2_values() -> tuple[float, ...]:
    """The task parameters whose square root a capture step takes (sqrt(sigma2)): the paper's
    0.15 first, then the rest of the depth grid's (:data:`jaxattn.experiments.depth.SIGMA2`)."""
    from jaxattn.experiments.depth import SIGMA2

    return (0.15,) + tuple(v for v in SIGMA2 if v != 0.15)


def _ops(x, y):
    """The float operations of a capture step whose rounding a compiler may choose: a square
    root (of sigma2), a division (epsilon-greedy's), and floor and int32 conversion (the
    mesh's bins)."""
    return (jnp.sqrt(x), x / y, jnp.floor(x * y).astype(jnp.int32))


def ops_agree(n: int = 1 << 20, seed: int = 0, block: int = 128, interpret: bool = False,
              kernel_ops=_ops) -> dict:  # fmt: skip
    """The fused kernel's float operations against XLA's, bit for bit, on this device: ``n``
    random positive floats ``x`` (the sigma2 values of :func:`sigma2_values` first) and
    divisors ``y`` in (1e-3, 1], ``kernel_ops(x, y)`` evaluated in a Pallas kernel lowered as the
    library's (one lane per element, ``block`` per GPU program) and ``_ops`` under ``jax.jit``.
    Counts the elements whose bits differ per operation and lists the sigma2 values whose square
    root does: a difference there would part a run's kernel and XLA paths (the XLA path on a GPU
    divides with PTX ``div.full``, Triton too; both take their square root from libdevice or
    LLVM, with flags of their own). The square root is measured twice, as the library lowers it
    and under :func:`jaxattn.chunk_pallas.precise_sqrt_lowering` (``sqrt.rn``): ``*_precise``.
    On a CPU (``interpret``) both sides are XLA's operations."""
    import contextlib

    from jax.experimental import pallas as pl

    from jaxattn import chunk_pallas

    sigma2 = sigma2_values()
    rng = np.random.default_rng(seed)
    n = -(-max(n, len(sigma2)) // block) * block
    x = np.exp(rng.uniform(-12.0, 12.0, n)).astype(np.float32)
    x[: len(sigma2)] = np.asarray(sigma2, np.float32)
    y = rng.uniform(1e-3, 1.0, n).astype(np.float32)
    want = [np.asarray(w) for w in jax.jit(_ops)(x, y)]
    shapes = tuple(jax.ShapeDtypeStruct((n,), w.dtype) for w in want)

    def in_kernel(lowering):  # a kernel of its own each time: JAX caches a function's lowering
        def kernel(x_ref, y_ref, *out_refs):
            i = pl.program_id(0) * block + jnp.arange(block, dtype=jnp.int32)
            for ref, v in zip(out_refs, kernel_ops(x_ref[i], y_ref[i]), strict=True):
                ref[i] = v

        with lowering() as swapped:
            call = chunk_pallas._pallas_call(kernel, n // block, shapes, {}, interpret, block)
            return [np.asarray(g) for g in call(x, y)], bool(swapped)

    def differ(a, b):  # elements whose bits differ
        return a.view(np.uint32) != b.view(np.uint32)

    got, _ = in_kernel(contextlib.nullcontext)
    (precise, *_), swapped = in_kernel(chunk_pallas.precise_sqrt_lowering)
    out = {"n": n, "device": jax.devices()[0].device_kind, "interpret": interpret,
           "sqrt_precise_lowered": swapped and not interpret}  # fmt: skip
    for name, a, b in zip(("sqrt", "div", "floor_int"), got, want, strict=True):
        out[f"{name}_differ"] = int(differ(a, b).sum())
    out["sqrt_precise_differ"] = int(differ(precise, want[0]).sum())
    k = len(sigma2)
    for key, root in (("sigma2_sqrt_differ", got[0]), ("sigma2_sqrt_precise_differ", precise)):
        flags = differ(root[:k], want[0][:k])
        out[key] = [v for v, f in zip(sigma2, flags, strict=True) if f]
    return out


def fig3_train(sets: int, trials: int, backend: str) -> dict:
    cfg = C.CaptureExperiment(run=C.RunConfig(sets=sets, trials=trials, backend=backend))
    t0 = time.perf_counter()
    r = train_capture(cfg)
    return {"backend": backend, "ran": r.chunk_backend, "sets": sets, "trials": trials,
            "wall_s": time.perf_counter() - t0, "compile_s": r.compile_s, "run_s": r.run_s,
            "device": r.device}  # fmt: skip


def draws_program(sets: int, chunk: int):
    """``(draws, keys, n_learners)``: the paper-scale config's chunk draws
    (:func:`jaxattn.draws.chunk_draws` of ``chunk`` trials from ``trial0``) as a function of
    ``(set keys, trial0)``, and the keys of ``sets`` sets."""
    cfg = C.CaptureExperiment()
    task, _, tparams, _, names = build_capture(cfg)
    keys = set_keys(cfg.run.seed, range(sets))
    return (lambda k, t: chunk_draws(task, k, t, chunk, tparams, len(names))), keys, len(names)


def compile_split(sets: int, chunk: int) -> dict:
    """Where a chunk's compile goes, at ``sets`` x the three learners on one device: the chunk's
    random draws alone (:func:`jaxattn.draws.chunk_draws`, which both paths run first), then the
    whole chunk function of each path; tracing and lowering apart from XLA's compile; each with
    XLA's default options and with ``jaxattn.train.FAST_CPU_COMPILE`` (LLVM -O1), whatever the
    platform (on a CPU the draws compiled 2.45 s at -O2 and 0.85 s at -O1, running as fast)."""
    cfg = C.CaptureExperiment()
    draws, keys, n_learners = draws_program(sets, chunk)
    out = {"sets": sets, "chunk": chunk}
    t0 = time.perf_counter()
    lowered = jax.jit(draws).lower(keys, jnp.int32(0))
    lower_s = time.perf_counter() - t0
    for label, options in (("default", None), ("O1", FAST_CPU_COMPILE)):
        t1 = time.perf_counter()
        lowered.compile(compiler_options=options)
        row = {"draws": {"lower_s": lower_s, "compile_s": time.perf_counter() - t1}}
        for backend in ("pallas", "xla"):
            try:
                b = build(sets * n_learners, chunk, jax.local_devices()[:1], cfg, backend,
                          compiler_options=options)  # fmt: skip
                row[backend] = {"lower_s": b.lower_s, "compile_s": b.compile_s - b.lower_s}
            except Exception as err:  # a lowering error is a result
                row[backend] = {"error": error_text(err)}
        out[label] = row
    return out


# PallasChunk fields other than the library's defaults, timed beside them (--variant-runs)
KERNEL_VARIANTS = {
    "draws loaded in their step": {"prefetch": False},
    "draws laid out lane by lane": {"draws_layout": "lanes"},
    "draws lane by lane, 4 runs per program": {"draws_layout": "lanes", "block": 4},
    # not a PallasChunk field: the kernel compiled with these XLA options
    "compiled at LLVM -O1": {"compiler_options": FAST_CPU_COMPILE},
}


def _ints(text):
    return tuple(int(x) for x in text.split(",") if x and int(x) > 0)


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(prog="python -m benchmarks.kernel")
    p.add_argument("--out", type=Path, default=Path("results/kernel"))
    p.add_argument("--same", type=_ints, default=(8, 400))
    p.add_argument("--runs", type=_ints, default=(300, 3000, 30_000, 300_000, 999_999))
    p.add_argument("--xla-runs", type=_ints, default=(300, 30_000))
    p.add_argument("--blocks", type=_ints, default=(128,))
    p.add_argument("--block-runs", type=_ints, default=(30_000,))
    p.add_argument("--variant-runs", type=_ints, default=())
    p.add_argument("--variants", default="", help="only the KERNEL_VARIANTS whose name has one "
                   "of these comma-separated words (default: all)")  # fmt: skip
    p.add_argument("--target-steps", type=float, default=1.5e8)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--fig3", type=_ints, default=(100, 20_000))
    p.add_argument("--compile-split", type=_ints, default=(), metavar="SETS,CHUNK")
    args = p.parse_args(argv)
    dev = jax.local_devices()
    out = {"device": dev[0].device_kind, "platform": dev[0].platform, "jax": jax.__version__}
    args.out.mkdir(parents=True, exist_ok=True)

    def log(key, row):
        print(json.dumps({key: row}), flush=True)
        out.setdefault(key, []).append(row)
        (args.out / "kernel.json").write_text(json.dumps(out, indent=1))

    if len(args.same) == 2:
        log("same", same_numbers(*args.same))
    for runs in args.runs:
        blocks = args.blocks if runs in args.block_runs else args.blocks[-1:]
        variants = [(b, None) for b in blocks]
        if runs in args.variant_runs:
            words = [w for w in args.variants.split(",") if w]
            variants += [(v.get("block", args.blocks[-1]),
                          {k: x for k, x in v.items() if k != "block"})
                         for name, v in KERNEL_VARIANTS.items()
                         if not words or any(w in name for w in words)]  # fmt: skip
        for block, kernel in variants:
            kernel = dict(kernel) if kernel is not None else None
            options = kernel.pop("compiler_options", None) if kernel else None
            try:
                row = throughput(runs, dev[:1], target_steps=args.target_steps,
                                 repeats=args.repeats, max_chunk=1000, backend="pallas",
                                 block=block, kernel=kernel, compiler_options=options)  # fmt: skip
                if options:
                    row["compiler_options"] = options
            except Exception as err:  # an OOM or a lowering error is a result
                row = {"runs": runs, "block": block, "kernel": kernel,
                       "error": error_text(err)}  # fmt: skip
                if options:
                    row["compiler_options"] = options
            log("scaling", row)
    for runs in args.xla_runs:
        try:
            row = throughput(runs, dev[:1], target_steps=min(args.target_steps, 3e7),
                             repeats=args.repeats, max_chunk=1000, backend="xla")  # fmt: skip
        except Exception as err:
            row = {"runs": runs, "backend": "xla", "error": error_text(err)}
        log("scaling", row)
    if len(args.fig3) == 2:
        for backend in ("pallas", "xla"):
            log("fig3_train", fig3_train(*args.fig3, backend))
    if len(args.compile_split) == 2:
        log("compile_split", compile_split(*args.compile_split))
    return out


if __name__ == "__main__":
    main(sys.argv[1:])
