"""JAX throughput of the capture learners, with the trainer's own chunk and entry points.

* :func:`throughput`: a learners-only batch (no reference policies, so ``runs`` counts exactly
  the learner runs) laid out as :func:`jaxattn.trainer.train.train` lays it out (flat tables per
  layer, sets spread over devices with ``shard_map``), compiled ahead of time, timed call by call;
* :func:`fig3`: ``jaxattn.app.runs.train_capture`` in a fresh process (its peak memory its own);
* :func:`whole_command`: ``jaxattn reproduce capture`` from a cold process to its exit.

One learner step is one decision plus one table update of one run.
"""

from __future__ import annotations

import dataclasses
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from jaxattn.app import config as C
from jaxattn.app.runs import build_capture, capture_task, train_capture
from jaxattn.core.draws import set_keys
from jaxattn.tasks.capture import CaptureTask
from jaxattn.trainer.options import FAST_CPU_COMPILE, CompileOptions
from jaxattn.trainer.train import chunk_runner, lowering, replicated, sharded_chunk_fn

from . import ROOT, stderr_tail

LEARNERS = ("sarsa1", "sarsa2", "proposed")
# the options jaxattn.app.runs.train_capture compiles with
BASE_OPTIONS = CompileOptions(cpu_compiler_options=FAST_CPU_COMPILE)


@dataclasses.dataclass(frozen=True)
class LearnersOnly(CaptureTask):
    """The capture task without its reference policies: every run of a batch is a learner."""

    @property
    def references(self):
        return {}


def runs_layout(runs: int) -> tuple[int, tuple[str, ...]]:
    """``runs`` learner runs as (sets, learners): 1 is one ``proposed``, else sets x 3."""
    if runs == 1:
        return 1, ("proposed",)
    if runs % len(LEARNERS):
        raise ValueError(f"runs = {runs}: must be 1 or a multiple of {len(LEARNERS)}")
    return runs // len(LEARNERS), LEARNERS


def chunk_for(runs: int, target_steps: float, max_chunk: int = 1000, n_steps: int = 25) -> int:
    """Trials per call so that one call does about ``target_steps`` learner steps."""
    return int(min(max_chunk, max(1, round(target_steps / (runs * n_steps)))))


def throughput(runs: int, devices, *, target_steps: float, repeats: int, backend: str = "xla",
               options=BASE_OPTIONS) -> dict:  # fmt: skip
    """Learner steps/s of ``runs`` parallel learner runs of the paper's config on the chunk
    ``backend`` compiled with ``options``, on ``devices`` (on one when the sets do not split
    evenly): the compile's seconds (tracing and lowering included), then one warm-up call and
    the median of ``repeats`` timed calls of ``chunk_trials`` trials each, each ended by
    ``block_until_ready``. ``interpreted``: the fused kernel ran in Pallas' interpreter."""
    cfg, chunk = C.CaptureExperiment(), chunk_for(runs, target_steps)
    sets, names = runs_layout(runs)
    _, layers, tparams, lparams, all_names = build_capture(cfg)
    pick = np.asarray([all_names.index(n) for n in names])
    full = capture_task(cfg.task)
    task = LearnersOnly(**{f.name: getattr(full, f.name) for f in dataclasses.fields(full)
                           if f.name != "name"})  # fmt: skip
    devices = list(devices)[: max(1, min(len(devices), sets))]
    devices = devices if sets % len(devices) == 0 else devices[:1]
    platform, n = devices[0].platform, sets * len(names)
    trainer = chunk_runner(task, layers, chunk, backend, platform=platform, options=options)
    fn, shard = sharded_chunk_fn(trainer, devices)
    shapes = [(n, size * layers.n_actions) for size in layers.sizes]
    tables = tuple(jax.jit(lambda s=s: jnp.zeros(s, jnp.float32), out_shardings=shard)()
                   for s in shapes)  # fmt: skip
    keys = jax.device_put(set_keys(cfg.run.seed, range(sets)), shard)
    lp = jax.tree.map(lambda x: jax.device_put(np.broadcast_to(
        x[:, pick][None], (sets, 1, len(names)) + x.shape[2:]), shard), lparams)  # fmt: skip
    tparams = jax.device_put(tparams, replicated(shard))
    t0 = time.perf_counter()
    with lowering(trainer, n // len(devices), cfg.run.trials):
        lowered = jax.jit(fn, donate_argnums=0).lower(
            tables, keys, jnp.int32(0), jnp.int32(chunk), lp, tparams
        )
    call = lowered.compile(compiler_options=options.compiler_options(platform))
    compile_s, times, success = time.perf_counter() - t0, [], []
    for i in range(repeats + 1):  # the first call is the warm-up (allocation, threads' start)
        t0 = time.perf_counter()
        tables, out = call(tables, keys, jnp.int32(i * chunk), jnp.int32(chunk), lp, tparams)
        jax.block_until_ready((tables, out))
        times += [time.perf_counter() - t0] if i else []
        success += [float(np.asarray(out["success"]).mean())] if i else []
    sec, steps = float(np.median(times)), n * chunk * task.max_steps
    return {"backend": backend, "runs": n, "devices": len(devices),
            "interpreted": backend == "pallas" and platform != "gpu", "chunk_trials": chunk,
            "learner_steps_per_call": steps, "compile_s": compile_s, "run_s": sec,
            "run_s_all": times, "steps_per_s": steps / sec,
            "us_per_dependent_step": 1e6 * sec / (chunk * task.max_steps),
            "table_bytes": int(sum(np.prod(s) for s in shapes) * 4),
            "success_rate": float(np.mean(success))}  # fmt: skip


def _env() -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(ROOT), env.get("PYTHONPATH")]))
    return env


def _child(cmd: list[str], timeout_s: float, what: dict) -> tuple[dict | None, dict]:
    """Run ``cmd`` in a fresh process: (its last stdout line as JSON, {}) or (None, ``what``
    with its error)."""
    try:
        p = subprocess.run(cmd, cwd=ROOT, env=_env(), capture_output=True, text=True,
                           timeout=timeout_s, check=False)  # fmt: skip
    except subprocess.TimeoutExpired:
        return None, {**what, "error": f"timed out after {timeout_s:.0f} s"}
    if p.returncode != 0:
        return None, {**what, "error": stderr_tail(p.stderr)}
    return json.loads(p.stdout.strip().splitlines()[-1]), {}


def _fig3_child(sets: int, trials: int, backend: str, fields: dict) -> dict:
    """Inside the subprocess: ``train_capture`` at ``sets`` x ``trials`` on ``backend``."""
    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024  # Linux: KiB
    cfg = C.CaptureExperiment(run=C.RunConfig(sets=sets, trials=trials, backend=backend))
    t0 = time.perf_counter()
    res = train_capture(cfg, options=dataclasses.replace(BASE_OPTIONS, **fields))
    wall = time.perf_counter() - t0
    dev = jax.local_devices()[0]
    window = min(2000, trials)
    final = res.success[0, :, :, -window:].mean(axis=(0, 2))
    return {"sets": sets, "trials": trials, "learners": len(LEARNERS),
            "references": len(res.run_names) - len(LEARNERS), "wall_s": wall,
            "compile_s": res.compile_s, "run_s": res.run_s,
            "learner_steps_per_s_wall": sets * len(LEARNERS) * trials * 25 / wall,
            "peak_rss_bytes": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024,
            "rss_before_train_bytes": rss0,
            "device_peak_bytes": (dev.memory_stats() or {}).get("peak_bytes_in_use")
            if dev.platform != "cpu" else None,
            "device": res.device, "backend": res.chunk_backend,
            "final_success": dict(zip(res.run_names, map(float, final), strict=True))}  # fmt: skip


def fig3(sets: int, trials: int, backend: str, fields: dict | None = None,
         timeout_s: float = 1800) -> dict:  # fmt: skip
    """Paper Fig. 3's train call (``sets`` x 3 learners x ``trials``, references included) on
    the chunk ``backend`` with the bench's options (``fields`` of :class:`CompileOptions`), in
    a fresh process: wall, compile and run seconds, peak RSS (and device peak on a GPU), final
    success per run name; ``process_wall_s`` adds the interpreter's start and imports."""
    cmd = [sys.executable, "-m", "jaxattn.benchmarks.capture", "fig3", str(sets), str(trials),
           backend, json.dumps(fields or {})]  # fmt: skip
    t0 = time.perf_counter()
    out, err = _child(cmd, timeout_s, {"sets": sets, "trials": trials, "requested": backend})
    if out is None:
        return err
    return {**out, "requested": backend, "process_wall_s": time.perf_counter() - t0}


# The whole command's driver: the imports the command makes before its train call, then the
# command itself, as the `jaxattn` entry point runs it; the time marks on stdout.
_DRIVER = """import json, sys, time
from jaxattn.app import cli
cli._use_all_cores()
import jax, jaxattn.experiments.capture, jaxattn.app.runs, jaxattn.trainer.train
imported = time.time()
code = cli.main(sys.argv[1:])
print(json.dumps({"imported": imported, "returned": time.time(), "code": code}), flush=True)
cli.end_process(code)
"""


def whole_command(sets: int, trials: int, timeout_s: float = 1800) -> dict:
    """``jaxattn reproduce capture --sets S --trials T`` (its default chunk backend) from a
    cold process to its exit, split into ``import_s`` (the interpreter's start and the imports
    before the command runs), ``compile_s`` and ``run_s`` (the train call's, from its
    ``metrics.json``; ``checkpoint_s`` of the run is its snapshots and train states),
    ``files_s`` (the rest of the command: config, output folder, backend start, and the files
    after training: metrics, figures, Q-table outputs) and ``exit_s``; they add up to
    ``wall_s``."""
    with tempfile.TemporaryDirectory() as tmp:
        cmd = [sys.executable, "-c", _DRIVER, "reproduce", "capture", "--sets", str(sets),
               "--trials", str(trials), "--out", f"{tmp}/capture", "--no-progress"]  # fmt: skip
        start = time.time()
        marks, err = _child(cmd, timeout_s, {"sets": sets, "trials": trials})
        end = time.time()
        if marks is None:
            return err
        timing = json.loads(Path(f"{tmp}/capture/metrics.json").read_text())["timing"]
    main_s = marks["returned"] - marks["imported"]
    return {"sets": sets, "trials": trials, "wall_s": end - start,
            "import_s": marks["imported"] - start, "compile_s": timing["compile_s"],
            "run_s": timing["run_s"], "checkpoint_s": timing.get("checkpoint_s"),
            "files_s": main_s - timing["compile_s"] - timing["run_s"],
            "exit_s": end - marks["returned"], "backend": timing.get("chunk_backend"),
            "device": timing.get("device")}  # fmt: skip


if __name__ == "__main__":
    if len(sys.argv) == 6 and sys.argv[1] == "fig3":
        n_sets, n_trials, path, given = sys.argv[2:]
        print(json.dumps(_fig3_child(int(n_sets), int(n_trials), path, json.loads(given))))
    else:
        sys.exit("usage: python -m jaxattn.benchmarks.capture fig3 SETS TRIALS BACKEND FIELDS")
