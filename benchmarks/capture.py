"""JAX throughput of the capture learners, measured with the trainer's own compiled chunk.

* :func:`throughput` builds a learners-only batch (``sets`` x the three learners, no reference
  policies, so every run of the batch is a learner and ``runs`` counts exactly the learner steps),
  lays it out as :func:`jaxattn.train.train` does (flat ``[runs, cells*A]`` tables per layer, sets
  spread over devices with ``shard_map``), compiles ``Trainer.chunk_fn`` ahead of time
  (``lower().compile()``) and times repeated calls with ``block_until_ready``.
* :func:`fig3_paper_scale` times the real entry point, ``jaxattn.runs.train_capture`` at paper
  scale (100 sets x 3 learners x 20,000 trials, references included), compile included, in a
  fresh subprocess so its peak memory is its own (RSS on CPU, device peak on a GPU).

One learner step = one decision plus one table update of one run.
"""

from __future__ import annotations

import json
import os
import re
import resource
import subprocess
import sys
import time
from dataclasses import dataclass, replace
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import jaxattn
from jaxattn import chunk_pallas
from jaxattn import config as C
from jaxattn.draws import set_keys
from jaxattn.runs import build_capture, capture_task, train_capture
from jaxattn.tasks.capture import CaptureTask
from jaxattn.train import chunk_runner, lowering, sharded_chunk_fn

from . import stderr_tail

LEARNERS = ("sarsa1", "sarsa2", "proposed")
ROOT = Path(jaxattn.__file__).resolve().parents[1]  # holds jaxattn: a checkout or site-packages


@dataclass(frozen=True)
class LearnersOnly(CaptureTask):
    """The capture task without its reference policies: every run of a batch is a learner."""

    @property
    def references(self):
        return {}


def learners_only(task: CaptureTask) -> LearnersOnly:
    fields = {f: getattr(task, f) for f in task.__dataclass_fields__ if f != "name"}
    return LearnersOnly(**fields)


def runs_layout(runs: int) -> tuple[int, tuple[str, ...]]:
    """``runs`` learner runs as (sets, learners): 1 -> one ``proposed``; else sets x 3 learners."""
    if runs == 1:
        return 1, ("proposed",)
    if runs % len(LEARNERS):
        raise ValueError(f"runs = {runs}: must be 1 or a multiple of {len(LEARNERS)}")
    return runs // len(LEARNERS), LEARNERS


@dataclass
class Batch:
    """A compiled chunk function and its device inputs (the layout of ``jaxattn.train.train``)."""

    compiled: object
    tables: tuple
    keys: object
    lparams: object
    tparams: object
    runs: int
    chunk: int
    n_steps: int
    n_devices: int
    compile_s: float  # lowering and XLA's compile together
    table_bytes: int
    lower_s: float = 0.0  # of compile_s: tracing and lowering to StableHLO

    def call(self, trial0: int):
        """One chunk from trial ``trial0``; keeps the tables and returns the chunk's per-trial
        outputs (``chunk_fn``'s dict: ``success``, ``finite``)."""
        out = self.compiled(
            self.tables, self.keys, jnp.int32(trial0), jnp.int32(self.chunk), self.lparams,
            self.tparams,
        )  # fmt: skip
        self.tables = out[0]
        return out[1]


def build(
    runs: int,
    chunk: int,
    devices,
    cfg: C.CaptureExperiment | None = None,
    backend: str = "xla",
    block: int = chunk_pallas.BLOCK,
    compiler_options: dict | None = None,
    kernel: dict | None = None,
) -> Batch:
    """Lay out ``runs`` learner runs for ``chunk`` trials per call and compile ahead of time
    (with XLA ``compiler_options``, if any), for the chunk ``backend`` (``xla`` or ``pallas``:
    the library's own chunk objects; the kernel with ``block`` runs per GPU program and the
    other :class:`~jaxattn.chunk_pallas.PallasChunk` fields in ``kernel``)."""
    cfg = cfg or C.CaptureExperiment()
    sets, names = runs_layout(runs)
    task0, layers, tparams, lparams, all_names = build_capture(cfg)
    pick = jnp.asarray([all_names.index(n) for n in names])
    task = learners_only(capture_task(cfg.task))
    devices = list(devices)[: max(1, min(len(devices), sets))]
    trainer = chunk_runner(task, layers, chunk, backend, platform=devices[0].platform)
    if backend == "pallas" and (block != chunk_pallas.BLOCK or kernel):
        trainer = replace(trainer, block=block, **(kernel or {}))
    n_dev = len(devices)
    if sets % n_dev:
        devices, n_dev = devices[:1], 1
    n_learners = len(names)
    lp = jax.tree.map(
        lambda x: jnp.broadcast_to(x[:, pick][None], (sets, 1, n_learners) + x.shape[2:]), lparams
    )
    keys = set_keys(cfg.run.seed, range(sets))
    fn, shard = sharded_chunk_fn(trainer, devices)
    n = sets * n_learners
    shapes = [(n, size * layers.n_actions) for size in layers.sizes]
    tables = tuple(
        jax.jit(lambda s=s: jnp.zeros(s, jnp.float32), out_shardings=shard)() for s in shapes
    )
    keys, lp = jax.device_put(keys, shard), jax.tree.map(lambda x: jax.device_put(x, shard), lp)
    if n_dev == 1:
        tparams = jax.device_put(tparams, devices[0])
    t0 = time.perf_counter()
    args = (jnp.int32(0), jnp.int32(chunk), lp, tparams)
    # lowered as the trainer lowers it for a run of these runs at the default length
    with lowering(trainer, n // n_dev, cfg.run.trials):
        lowered = jax.jit(fn, donate_argnums=0).lower(tables, keys, *args)
    lower_s = time.perf_counter() - t0
    compiled = lowered.compile(compiler_options=compiler_options)
    compile_s = time.perf_counter() - t0
    del task0
    return Batch(
        compiled=compiled,
        tables=tables,
        keys=keys,
        lparams=lp,
        tparams=tparams,
        runs=n,
        chunk=chunk,
        n_steps=task.max_steps,
        n_devices=n_dev,
        compile_s=compile_s,
        table_bytes=int(sum(np.prod(s) for s in shapes) * 4),
        lower_s=lower_s,
    )


def chunk_for(runs: int, target_steps: float, max_chunk: int = 1000, n_steps: int = 25) -> int:
    """Trials per call so that one call does about ``target_steps`` learner steps."""
    return int(min(max_chunk, max(1, round(target_steps / (runs * n_steps)))))


def throughput(
    runs: int,
    devices,
    *,
    target_steps: float = 2e6,
    repeats: int = 5,
    max_chunk: int = 1000,
    cfg: C.CaptureExperiment | None = None,
    backend: str = "xla",
    block: int = chunk_pallas.BLOCK,
    kernel: dict | None = None,
    compiler_options: dict | None = None,
) -> dict:
    """Learner steps/s of ``runs`` parallel learner runs: compile time apart, median of
    ``repeats`` timed calls after one warm-up call, each call ``chunk`` trials of every run;
    ``compiler_options`` are XLA's, for the chunk's compile."""
    chunk = chunk_for(runs, target_steps, max_chunk)
    b = build(
        runs, chunk, devices, cfg, backend, block, kernel=kernel, compiler_options=compiler_options
    )
    trial = 0
    jax.block_until_ready(b.call(trial))  # warm-up (first-call allocation, thread start-up)
    trial += chunk
    times, succ_sum = [], 0.0
    for _ in range(repeats):
        t0 = time.perf_counter()
        succ = b.call(trial)
        jax.block_until_ready((succ, b.tables))
        times.append(time.perf_counter() - t0)
        succ_sum += float(np.asarray(succ["success"]).mean())
        trial += chunk
    sec = float(np.median(times))
    steps = b.runs * chunk * b.n_steps
    return {
        "backend": backend,
        "block": block if backend == "pallas" else None,
        "kernel": (kernel or {}) if backend == "pallas" else None,
        "runs": b.runs,
        "devices": b.n_devices,
        "chunk_trials": chunk,
        "learner_steps_per_call": steps,
        "compile_s": b.compile_s,
        "run_s": sec,
        "run_s_all": times,
        "steps_per_s": steps / sec,
        "us_per_dependent_step": 1e6 * sec / (chunk * b.n_steps),
        "table_bytes": b.table_bytes,
        "success_rate": succ_sum / repeats,
    }


def jax_success(sets: int, trials: int, seed: int = 0, devices=None) -> tuple[np.ndarray, tuple]:
    """``train_capture`` at ``sets`` x ``trials`` (references included): success bool
    ``[sets, runs, trials]`` and run names, for the statistical agreement check."""
    cfg = C.CaptureExperiment(run=C.RunConfig(sets=sets, trials=trials, seed=seed))
    cfg = C.set_field(cfg, "checkpoint.trials", (trials,))
    res = train_capture(cfg, devices=devices)
    return np.asarray(res.success[0]), res.run_names


# -- where the time goes ----------------------------------------------------------------------


# Events that contain others (runtime, dispatch, the while loops themselves): left out of the sum.
_WRAPPER = re.compile(
    r"ThunkExecutor|Pjit|Execute|shard_arg|DevicePut|CopyToMemorySpace|Wait for|^while|"
    r"ParseArguments|^end: "
)


def profile(runs: int, chunk: int, devices, trace_dir: str | Path, top: int = 30) -> dict:
    """One timed chunk call under ``jax.profiler`` (perfetto trace), summed per op name.

    Returns the ``top`` ops by total time, per process (host threads; on a GPU also the device
    stream), with count and time per dependent step (``chunk`` x 25 steps). Python frames are
    left out, and so are events that contain others (runtime, dispatch, while loops). On the
    CPU every XLA thunk is an event; on a GPU every kernel is.
    """
    import gzip

    b = build(runs, chunk, devices)
    jax.block_until_ready(b.call(0))
    with jax.profiler.trace(str(trace_dir), create_perfetto_trace=True):
        t0 = time.perf_counter()
        jax.block_until_ready(b.call(chunk))
        traced_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    jax.block_until_ready(b.call(2 * chunk))
    untraced_s = time.perf_counter() - t0
    files = sorted(Path(trace_dir).rglob("perfetto_trace.json.gz"))
    events = json.load(gzip.open(files[-1]))["traceEvents"]
    procs = {
        e["pid"]: e["args"]["name"]
        for e in events
        if e.get("ph") == "M" and e.get("name") == "process_name"
    }
    total: dict = {}
    for e in events:
        if e.get("ph") != "X" or e["name"].startswith("$") or _WRAPPER.search(e["name"]):
            continue
        key = (procs.get(e["pid"], str(e["pid"])), e["name"])
        t, n = total.get(key, (0.0, 0))
        total[key] = (t + e.get("dur", 0.0), n + 1)
    steps = chunk * b.n_steps
    rows = sorted(total.items(), key=lambda kv: -kv[1][0])[:top]
    return {
        "runs": b.runs,
        "chunk_trials": chunk,
        "dependent_steps": steps,
        "call_s_traced": traced_s,
        "call_s_untraced": untraced_s,
        "ops": [
            {"process": p, "op": name, "count": n, "total_us": t, "us_per_step": t / steps}
            for (p, name), (t, n) in rows
        ],
    }


# -- the whole command, in a subprocess --------------------------------------------------------


def whole_command(sets: int = 100, trials: int = 20_000, timeout_s: float = 900) -> dict:
    """``jaxattn reproduce capture`` (default backend: ``auto``) from a cold process to its exit,
    and where the time goes: the interpreter and imports (timed apart, in a second cold
    process), compile and run of the train call, checkpoint writes inside it (``metrics.json``
    timing), and the rest (config, metrics, figures, Q-table outputs)."""
    import tempfile

    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(ROOT), env.get("PYTHONPATH")]))
    with tempfile.TemporaryDirectory() as tmp:
        cmd = [sys.executable, "-m", "jaxattn.cli", "reproduce", "capture", "--sets", str(sets),
               "--trials", str(trials), "--out", f"{tmp}/capture", "--no-progress"]  # fmt: skip
        t0 = time.perf_counter()
        try:
            out = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True,
                                 timeout=timeout_s, check=False)  # fmt: skip
        except subprocess.TimeoutExpired:
            return {"sets": sets, "trials": trials, "error": f"timed out after {timeout_s} s"}
        wall = time.perf_counter() - t0
        if out.returncode != 0:
            return {"sets": sets, "trials": trials, "error": stderr_tail(out.stderr)}
        timing = json.loads(Path(f"{tmp}/capture/metrics.json").read_text())["timing"]
    modules = "jaxattn.cli, jaxattn.experiments.capture, jaxattn.experiments.qtables, jaxattn.plots"
    imp = [sys.executable, "-c", f"import jax; jax.devices(); import {modules}"]
    t0 = time.perf_counter()
    subprocess.run(imp, cwd=ROOT, env=env, capture_output=True, check=False, timeout=timeout_s)
    import_s = time.perf_counter() - t0
    train_s = timing["compile_s"] + timing["run_s"]
    return {
        "sets": sets,
        "trials": trials,
        "wall_s": wall,
        "import_s": import_s,
        "compile_s": timing["compile_s"],
        "run_s": timing["run_s"],
        "checkpoint_s": timing.get("checkpoint_s"),
        "checkpoint_write_s": timing.get("checkpoint_write_s"),
        "rest_s": wall - import_s - train_s,
        "backend": timing.get("chunk_backend"),
        "device": timing.get("device"),
    }


# -- paper-scale Fig. 3, in a subprocess -------------------------------------------------------


def _peak_rss_bytes() -> int:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024  # Linux: KiB


def _fig3_child(sets: int, trials: int, backend: str = "auto") -> dict:
    """Runs inside the subprocess: time ``train_capture`` at ``sets`` x ``trials``."""
    from jaxattn.experiments.common import versions

    rss0 = _peak_rss_bytes()
    cfg = C.CaptureExperiment(run=C.RunConfig(sets=sets, trials=trials, backend=backend))
    t0 = time.perf_counter()
    res = train_capture(cfg)
    wall = time.perf_counter() - t0
    dev = jax.local_devices()[0]
    stats = dev.memory_stats() if dev.platform != "cpu" else None
    window = min(2000, trials)
    final = res.success[0, :, :, -window:].mean(axis=(0, 2))
    return {
        "sets": sets,
        "trials": trials,
        "learners": len(LEARNERS),
        "references": len(res.run_names) - len(LEARNERS),
        "learner_steps": sets * len(LEARNERS) * trials * 25,
        "wall_s": wall,
        "compile_s": res.compile_s,
        "run_s": res.run_s,
        "other_s": wall - res.compile_s - res.run_s,
        "learner_steps_per_s_wall": sets * len(LEARNERS) * trials * 25 / wall,
        "peak_rss_bytes": _peak_rss_bytes(),
        "rss_before_train_bytes": rss0,
        "device_peak_bytes": (stats or {}).get("peak_bytes_in_use"),
        "device": res.device,
        "backend": res.chunk_backend,
        "platform": res.backend,
        "final_success": dict(zip(res.run_names, map(float, final), strict=True)),
        "final_window_trials": window,
        "versions": versions(),
    }


def fig3_paper_scale(
    sets: int = 100, trials: int = 20_000, timeout_s: float = 900, backend: str = "auto"
) -> dict:
    """Wall time of ``train_capture`` at ``sets`` x ``trials``, compile included, in a fresh
    process (same environment, so the same XLA device count); plus its peak memory."""
    cmd = [sys.executable, "-m", "jaxattn.benchmarks.capture", "--fig3", str(sets), str(trials)]
    cmd.append(backend)
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(ROOT), env.get("PYTHONPATH")]))
    t0 = time.perf_counter()
    try:
        out = subprocess.run(
            cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=timeout_s, check=False
        )
    except subprocess.TimeoutExpired:
        return {"sets": sets, "trials": trials, "error": f"timed out after {timeout_s} s"}
    process_s = time.perf_counter() - t0
    if out.returncode != 0:
        return {"sets": sets, "trials": trials, "error": stderr_tail(out.stderr)}
    result = json.loads(out.stdout.strip().splitlines()[-1])
    result["process_wall_s"] = process_s  # interpreter start and jax import included
    return result


if __name__ == "__main__":
    if len(sys.argv) == 5 and sys.argv[1] == "--fig3":
        print(json.dumps(_fig3_child(int(sys.argv[2]), int(sys.argv[3]), sys.argv[4])))
    else:
        print("usage: python -m benchmarks.capture --fig3 SETS TRIALS", file=sys.stderr)
        sys.exit(2)
