"""Where the paper-scale train call's time goes, and what its compile is made of.

    python -m benchmarks.train_call --out DIR [--sets 100] [--trials 20000] [--chunk 1000]

Every variant runs in a fresh process of its own, so that no compile is served by a cache that
an earlier variant filled (XLA keeps compiled GPU kernels for a process's life):

* ``call``: ``jaxattn.runs.train_capture`` at the default config (``run.backend=auto``), after
  Pallas' imports on a GPU as the CLI's backend thread makes them (``preload_s``), with a
  mark at each stage of :func:`jaxattn.train.train`: building the parameters, the set keys and
  zero tables, tracing and lowering the chunk, XLA's compile, the first chunk, the other
  chunks, and the copies back to the host.
* ``call_one_program``: the same with the fused chunk as one program instead of two (its draws
  and its kernel, compiled on two threads at once: :data:`jaxattn.train.TWO_PROGRAMS`).
* ``call_block_4``: the same with 4 runs per GPU program instead of 128
  (:data:`jaxattn.chunk_pallas.BLOCK`): 125 programs at paper scale, about one per SM, each
  program's tables small enough for its SM's L1 cache.
* ``call_lanes`` / ``call_lanes_block_4``: the same with the draws laid out lane by lane
  (:data:`jaxattn.chunk_pallas.DRAWS_LAYOUT`), with 128 or 4 runs per GPU program.
* ``call_O1`` / ``call_block_4_O1``: ``call`` or ``call_block_4`` with every compile at LLVM
  -O1 (XLA's ``xla_backend_optimization_level=1``, passed to each ``Lowered.compile``).
* ``call_profile``: the ``call`` variant under ``jax.profiler`` (XLA's own trace events, no
  Python tracer): per event name (and XLA module), how many, their total time and when the
  first began and the last ended, in seconds from the call; the GPU's kernels apart. It says
  what the compile is made of (XLA's passes, LLVM, Triton's stages, ptxas) on the machine that
  runs it; the profiler's own cost makes its marks a little later than ``call``'s.
* ``call_xla_rng``: the same with the fused chunk's draws lowered to XLA's own ops (JAX's
  default) instead of threefry's GPU kernel (:data:`jaxattn.chunk_pallas.RNG_KERNEL_LOWERING`).
* ``first_compile``: two tiny programs compiled one after the other, then the fused chunk:
  what a process's first compile pays once (the compiler's own start) apart from the chunk's.
* ``start_serial`` / ``start_overlap``: a command's start, after ``import jax``: the backend
  (on a GPU the CUDA context) and then the imports of the trainer, orbax and the figure code,
  or the backend started on a thread while the imports run (does the backend's start release
  the interpreter?).
* ``draws`` / ``draws_rng_kernel``: the chunk's random draws alone
  (:func:`jaxattn.draws.chunk_draws`) with JAX's default lowering of threefry and with its GPU
  kernel lowering (``jax_threefry_gpu_kernel_lowering``); lowering, compile and a warm call
  apart, and whether the two give the same bits.
* ``chunk`` / ``chunk_rng_kernel`` / ``kernel_only``: the capture chunk of ``sets`` x the three
  learners on one device, each path's whole chunk function: ``chunk`` with the draws lowered
  to XLA's ops (both paths), ``chunk_rng_kernel`` the fused chunk as the library lowers it
  (threefry's GPU kernel); ``kernel_only`` is the fused kernel with its draws replaced by zeros
  (what the kernel itself costs to compile). The other variants lower as the library does.
* ``chunk_opts``: the chunk compiled with XLA options that might shorten a GPU compile.
* ``blocks``: the fused chunk with 32, 64 and 128 runs per GPU program (the paper-scale call has
  few programs, so its run time is one program's latency).

Writes ``DIR/train_call.json`` and prints a table. On a CPU the same variants run (the kernel
interpreted), which checks the script; only GPU times answer its question.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from . import error_text, stderr_tail

VARIANTS = ("call", "call_one_program", "call_block_4", "call_lanes", "call_lanes_block_4",
            "call_O1", "call_block_4_O1", "call_profile", "call_xla_rng", "first_compile",
            "start_serial", "start_overlap", "draws", "draws_rng_kernel", "chunk",
            "chunk_rng_kernel", "kernel_only", "chunk_opts", "blocks")  # fmt: skip
BLOCKS = (32, 64, 128)
OPTION_SETS = {
    "autotune 0": {"xla_gpu_autotune_level": 0},
    "LLVM -O1": {"xla_backend_optimization_level": 1},
}


def _rng_kernel(on: bool):
    """JAX's ``jax_threefry_gpu_kernel_lowering`` for what is lowered inside (a context), and
    for the fused chunk's own lowering (:data:`jaxattn.chunk_pallas.RNG_KERNEL_LOWERING`)."""
    from jaxattn import chunk_pallas

    chunk_pallas.RNG_KERNEL_LOWERING = on
    return chunk_pallas.rng_kernel_lowering(on)


def _warm_ms(fn, *args, repeats: int = 5) -> float:
    import jax

    jax.block_until_ready(fn(*args))
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
    return round(1e3 * sorted(times)[len(times) // 2], 3)


def call(sets: int, trials: int, chunk: int) -> dict:
    """The train call with a mark at each stage (seconds from the call), wrapped as
    :mod:`benchmarks.timeline` wraps a whole command."""
    import jax

    import jaxattn.train as T
    from jaxattn import config as C
    from jaxattn import runs

    from . import timeline

    for owner, name in [(runs, "build_configs"), (T, "sharded_chunk_fn"), (T, "sharded_programs"),
                        (jax.stages.Traced, "lower"), (jax.stages.Lowered, "compile")]:  # fmt: skip
        timeline._wrap(owner, name)
    cfg = C.CaptureExperiment(run=C.RunConfig(sets=sets, trials=trials, chunk=chunk))
    n_chunks = [0]

    def on_chunk(p):
        n_chunks[0] += 1
        if n_chunks[0] == 1:
            timeline.mark("first chunk done")

    timeline.mark("call")
    r = runs.train_capture(cfg, on_chunk=on_chunk)
    timeline.mark("returned")
    start = next(t for t, name in timeline.MARKS if name == "call")
    marks = [(name, round(t - start, 4)) for t, name in timeline.MARKS if t >= start]
    return {"marks": marks, "compile_s": r.compile_s, "run_s": r.run_s, "ran": r.chunk_backend,
            "device": r.device, "chunks": n_chunks[0]}  # fmt: skip


PROFILE_TOP = 60  # event names kept per kind (host, device) in call_profile's summary


def profile_summary(path, call_name: str, top: int = PROFILE_TOP) -> dict:
    """The events of a ``jax.profiler`` trace (an ``.xplane.pb``), aggregated by name and XLA
    module (a device's events by line and name): count, total seconds, first start and last end
    in seconds from the event named ``call_name``; host threads and devices apart, the ``top``
    longest in total of each."""
    from jax.profiler import ProfileData

    data = ProfileData.from_file(str(path))
    events = []  # (device?, name, start_ns, duration_ns)
    for plane in data.planes:
        device = not plane.name.startswith("/host")
        for line in plane.lines:
            for ev in line.events:
                if device:  # a device's lines (streams, XLA modules, XLA ops) apart
                    name = f"{line.name}: {ev.name}"
                else:
                    stats = dict(ev.stats)
                    module = stats.get("module") or stats.get("hlo_module")
                    name = ev.name if not module else f"{ev.name} [{module}]"
                events.append((device, name, ev.start_ns, ev.duration_ns))
    t0 = min((s for d, n, s, _ in events if n == call_name), default=0.0)
    out = {}
    for device in (False, True):
        rows: dict[str, list] = {}
        for d, name, start, dur in events:
            if d != device or name.startswith("ThreadpoolListener"):
                continue
            r = rows.setdefault(name, [0, 0.0, start, start + dur])
            r[0] += 1
            r[1] += dur
            r[2] = min(r[2], start)
            r[3] = max(r[3], start + dur)
        kept = sorted(rows.items(), key=lambda kv: -kv[1][1])[:top]
        out["device" if device else "host"] = [
            {"name": name[:160], "count": c, "total_s": round(tot / 1e9, 4),
             "first_s": round((a - t0) / 1e9, 4), "last_end_s": round((b - t0) / 1e9, 4)}
            for name, (c, tot, a, b) in kept
        ]  # fmt: skip
    return out


def profiled_call(sets: int, trials: int, chunk: int, log_dir: Path) -> dict:
    """:func:`call` under ``jax.profiler`` (no Python tracer), with its trace summarised."""
    import jax

    options = jax.profiler.ProfileOptions()
    options.python_tracer_level = 0  # XLA's and JAX's own events only: the tracer's cost is less
    name = "jaxattn train call"
    jax.profiler.start_trace(str(log_dir), profiler_options=options)
    try:
        with jax.profiler.TraceAnnotation(name):
            out = call(sets, trials, chunk)
    finally:
        jax.profiler.stop_trace()
    paths = sorted(log_dir.glob("**/*.xplane.pb"), key=lambda p: p.stat().st_mtime)
    out["profile"] = profile_summary(paths[-1], name) if paths else {"error": "no trace written"}
    return out


START_MODULES = ("jaxattn.runs", "jaxattn.experiments.capture", "orbax.checkpoint", "jaxattn.plots")


def start(overlap: bool) -> dict:
    import importlib
    import threading

    import jax

    spent = {}

    def backend():
        t = time.perf_counter()
        jax.devices()
        spent["backend_s"] = time.perf_counter() - t

    t0 = time.perf_counter()
    thread = threading.Thread(target=backend)
    if overlap:
        thread.start()
    else:
        backend()
    t1 = time.perf_counter()
    for m in START_MODULES:
        importlib.import_module(m)
    spent["imports_s"] = time.perf_counter() - t1
    if overlap:
        thread.join()
    spent["wall_s"] = time.perf_counter() - t0
    return spent


def first_compile(sets: int, chunk: int) -> dict:
    import jax
    import jax.numpy as jnp

    from .capture import build

    out = {}
    for name, fn in (("tiny 1", lambda x: x + 1), ("tiny 2", lambda x: x * 2)):
        t0 = time.perf_counter()
        lowered = jax.jit(fn).lower(jnp.zeros(4, jnp.float32))
        t1 = time.perf_counter()
        lowered.compile()
        out[name] = {"lower_s": t1 - t0, "compile_s": time.perf_counter() - t1}
    b = build(3 * sets, chunk, jax.local_devices()[:1], None, "pallas")
    out["chunk"] = {"lower_s": b.lower_s, "compile_s": b.compile_s - b.lower_s,
                    "run_ms": _warm_ms(b.call, 0, repeats=3)}  # fmt: skip
    return out


def draws(sets: int, chunk: int, rng_kernel: bool) -> dict:
    import jax
    import jax.numpy as jnp
    import numpy as np

    from .kernel import draws_program

    fn, keys, _ = draws_program(sets, chunk)
    t0 = time.perf_counter()
    with _rng_kernel(rng_kernel):
        lowered = jax.jit(fn).lower(keys, jnp.int32(0))
    lower_s = time.perf_counter() - t0
    t1 = time.perf_counter()
    compiled = lowered.compile()
    out = {"lower_s": lower_s, "compile_s": time.perf_counter() - t1,
           "run_ms": _warm_ms(compiled, keys, jnp.int32(0))}  # fmt: skip
    if rng_kernel:  # the same bits as the default lowering? (after the timing)
        with _rng_kernel(False):
            ref = jax.jit(fn)(keys, jnp.int32(0))
        mine = compiled(keys, jnp.int32(0))
        out["bits_equal"] = all(
            bool(np.array_equal(np.asarray(a), np.asarray(b)))
            for a, b in zip(jax.tree.leaves(ref), jax.tree.leaves(mine), strict=True)
        )
    return out


def chunk_compile(sets: int, chunk: int, variant: str) -> dict:
    import jax
    import jax.numpy as jnp

    from jaxattn import chunk_pallas

    from .capture import build

    rows = {}
    plain = [(None, {})]
    cases = {"chunk": plain, "chunk_rng_kernel": plain, "kernel_only": plain, "blocks": plain,
             "chunk_opts": list(OPTION_SETS.items())}[variant]  # fmt: skip
    if variant == "kernel_only":  # the kernel's inputs, without computing them
        real = chunk_pallas.chunk_draws

        def zero_draws(*a, **k):
            shapes = jax.eval_shape(lambda: real(*a, **k))
            return jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), shapes)

        chunk_pallas.chunk_draws = zero_draws
    backends = {"chunk": ("pallas", "xla"), "blocks": [f"pallas, block {b}" for b in BLOCKS]}
    for label, options in cases:
        for backend in backends.get(variant, ("pallas",)):
            key = backend if label is None else f"{backend}, {label}"
            block = int(backend.split()[-1]) if "block" in backend else chunk_pallas.BLOCK
            try:
                with _rng_kernel(variant != "chunk"):
                    b = build(3 * sets, chunk, jax.local_devices()[:1], None, backend.split(",")[0],
                              block=block, compiler_options=options or None)  # fmt: skip
                run_ms = _warm_ms(b.call, 0, repeats=3)
                rows[key] = {"lower_s": b.lower_s, "compile_s": b.compile_s - b.lower_s,
                             "run_ms": run_ms}  # fmt: skip
            except Exception as err:  # an unknown option or a lowering error is a result
                rows[key] = {"error": error_text(err)}
    return rows


def _compile_with(options: dict) -> None:
    """Every ``jax.stages.Lowered.compile`` of this process with ``options`` added to its own."""
    import jax

    plain = jax.stages.Lowered.compile

    def compile_(self, compiler_options=None, **kwargs):
        return plain(self, compiler_options={**(compiler_options or {}), **options}, **kwargs)

    jax.stages.Lowered.compile = compile_


def _variant(variant: str, sets: int, trials: int, chunk: int) -> dict:
    if variant.startswith("call"):
        import jaxattn.train as T
        from jaxattn import chunk_pallas

        T.TWO_PROGRAMS = variant != "call_one_program"
        if "block_4" in variant:
            chunk_pallas.BLOCK = 4
        if variant.endswith("_O1"):  # every compile of the call with LLVM -O1
            _compile_with(OPTION_SETS["LLVM -O1"])
        if variant.startswith("call_lanes"):
            chunk_pallas.DRAWS_LAYOUT = "lanes"
        with _rng_kernel(variant != "call_xla_rng"):
            if variant == "call_profile":
                log_dir = os.environ.get("TRAIN_CALL_PROFILE") or tempfile.mkdtemp()
                return profiled_call(sets, trials, chunk, Path(log_dir))
            return call(sets, trials, chunk)
    if variant == "first_compile":
        return first_compile(sets, chunk)
    if variant.startswith("draws"):
        return draws(sets, chunk, variant == "draws_rng_kernel")
    return chunk_compile(sets, chunk, variant)


def child(variant: str, sets: int, trials: int, chunk: int) -> dict:
    t0 = time.perf_counter()
    import jax

    if variant.startswith("start"):  # times the backend's start itself
        out = start(variant == "start_overlap")
        ready = time.perf_counter() - t0
    else:
        jax.devices()
        ready = time.perf_counter() - t0
        preload_s = None
        if variant.startswith("call") and jax.default_backend() == "gpu":
            # as the CLI's backend thread does before the command's train call
            from jaxattn import chunk_pallas

            t1 = time.perf_counter()
            chunk_pallas.preload()
            preload_s = round(time.perf_counter() - t1, 3)
        out = {"preload_s": preload_s, **_variant(variant, sets, trials, chunk)}
    dev = jax.devices()[0]
    return {"variant": variant, "device": dev.device_kind, "platform": dev.platform,
            "jax": jax.__version__, "import_and_devices_s": round(ready, 3), **out}  # fmt: skip


def _table(rows: list[dict]) -> str:
    lines = []
    for r in rows:
        v = r.get("variant")
        if "error" in r:
            lines.append(f"{v:<18} error: {r['error'][:200]}")
        elif v.startswith("call"):
            m = dict(r["marks"])
            lines.append(f"{v:<18} {r['ran']} on {r['device']}, {r['chunks']} chunks, returned at "
                         f"{m.get('returned')} s; compile_s {r['compile_s']:.3f}, run_s "
                         f"{r['run_s']:.3f}")  # fmt: skip
            lines += [f"{'':<20}{t:8.3f} s  {name}" for name, t in r["marks"]]
            for kind, events in r.get("profile", {}).items():
                if not isinstance(events, list):  # {"error": ...}
                    lines.append(f"{'':<20}profile {kind}: {events}")
                    continue
                lines.append(f"{'':<20}profile, {kind}: total s, from s, to s, count, name")
                lines += [f"{'':<20}{e['total_s']:8.3f} {e['first_s']:8.3f} {e['last_end_s']:8.3f}"
                          f" {e['count']:6d}  {e['name'][:90]}" for e in events[:25]]  # fmt: skip
        elif v.startswith("draws"):
            extra = f", bits equal {r['bits_equal']}" if "bits_equal" in r else ""
            lines.append(f"{v:<18} lower {r['lower_s']:.3f} s, compile {r['compile_s']:.3f} s, "
                         f"warm call {r['run_ms']} ms{extra}")  # fmt: skip
        elif v.startswith("start"):
            lines.append(f"{v:<18} backend {r['backend_s']:.3f} s, imports {r['imports_s']:.3f} s, "
                         f"wall {r['wall_s']:.3f} s")  # fmt: skip
        else:
            for key, x in r.items():
                if isinstance(x, dict):
                    body = (
                        x["error"][:200]
                        if "error" in x
                        else f"lower {x['lower_s']:.3f} s, compile {x['compile_s']:.3f} s"
                        + (f", warm call {x['run_ms']} ms" if "run_ms" in x else "")
                    )
                    lines.append(f"{v:<18} {key:<22} {body}")
    return "\n".join(lines)


def main(argv=None) -> list[dict]:
    p = argparse.ArgumentParser(prog="python -m benchmarks.train_call")
    p.add_argument("--out", type=Path, default=Path("results/train_call"))
    p.add_argument("--sets", type=int, default=100)
    p.add_argument("--trials", type=int, default=20_000)
    p.add_argument("--chunk", type=int, default=1000)
    p.add_argument("--variants", default=",".join(VARIANTS))
    p.add_argument("--child", default=None, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.child:
        print(json.dumps(child(args.child, args.sets, args.trials, args.chunk)))
        return []
    args.out.mkdir(parents=True, exist_ok=True)
    rows = []
    for v in args.variants.split(","):
        sizes = ["--sets", str(args.sets), "--trials", str(args.trials), "--chunk", str(args.chunk)]
        cmd = [sys.executable, "-m", "benchmarks.train_call", "--child", v, *sizes]
        t0 = time.perf_counter()
        env = dict(os.environ, TRAIN_CALL_PROFILE=str(args.out / "profile"))
        proc = subprocess.run(cmd, capture_output=True, text=True, env=env)
        wall = round(time.perf_counter() - t0, 3)
        try:
            row = json.loads(proc.stdout.strip().splitlines()[-1])
        except (IndexError, json.JSONDecodeError):
            row = {"variant": v, "error": stderr_tail(proc.stderr)}
        row["process_wall_s"] = wall
        rows.append(row)
        print(_table([row]), flush=True)
        (args.out / "train_call.json").write_text(json.dumps(rows, indent=1))
    return rows


if __name__ == "__main__":
    main()
