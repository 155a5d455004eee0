"""From a config to a trained batch: the glue between :mod:`jaxattn.app.config` and the trainer.

>>> from jaxattn.app.config import CaptureExperiment, RunConfig
>>> result = train_capture(CaptureExperiment(run=RunConfig(sets=8, trials=500)))
>>> result.success.shape  # [sweep, sets, sarsa1 sarsa2 proposed reference1 reference2, trials]
(1, 8, 5, 500)
"""

from __future__ import annotations

import itertools
import math
import os
from collections.abc import Sequence
from typing import Any, NamedTuple

import jax
import numpy as np

from jaxattn.app import config as C
from jaxattn.core import defaults as D
from jaxattn.core import learners as L
from jaxattn.tasks.capture import CaptureParams, CaptureTask
from jaxattn.trainer.options import FAST_CPU_COMPILE, CompileOptions
from jaxattn.trainer.train import TrainResult, train


def capture_task(tc: C.CaptureConfig, n_layers: int = 2) -> CaptureTask:
    """The static capture task of a config, its observation built for ``n_layers`` layers."""
    static = {name: getattr(tc, name) for name in D.CAPTURE_TASK}
    static = {k: tuple(v) if isinstance(v, list) else v for k, v in static.items()}
    return CaptureTask(**static, n_layers=n_layers)


def capture_params(tc: C.CaptureConfig) -> CaptureParams:
    """The traced task parameters of a config, as 0-d NumPy arrays (jitted code takes them)."""
    return CaptureParams(**{name: getattr(tc, name) for name in D.CAPTURE_PARAMS}).as_numpy()


def learner_params(lc: C.LearnerConfig, n_layers: int) -> dict[str, L.LearnerParams]:
    """The config's learner presets, as NumPy arrays (:func:`jaxattn.core.learners.presets`)."""
    return L.presets(n_layers, lc.alpha, lc.lam, lc.epsilon, lc.gamma, lc.bias, numpy=True)


def as_grid(sweep) -> tuple[tuple[str, list], ...]:
    """A sweep in its one form, the axes of a grid: ``None`` -> ``()``; one ``(field,
    values)`` -> a one-axis grid; a sequence of them -> the grid of their Cartesian product."""
    if sweep is None:
        return ()
    if len(sweep) == 2 and isinstance(sweep[0], str):
        return ((sweep[0], list(sweep[1])),)
    return tuple((name, list(values)) for name, values in sweep)


def grid_points(sweep) -> list[tuple]:
    """The grid's points, one value per axis, the first axis outermost (``[()]``: no sweep)."""
    return list(itertools.product(*(values for _, values in as_grid(sweep))))


def sweep_configs(cfg: C.CaptureExperiment, sweep) -> list[C.CaptureExperiment]:
    """One config per sweep value, or per point of a grid of several fields (the order of
    :func:`grid_points`); just ``cfg`` without a sweep."""
    grid = as_grid(sweep)
    out = []
    for point in grid_points(grid):
        c = cfg
        for (name, _), value in zip(grid, point, strict=True):
            c = C.set_field(c, name, value)
        out.append(c)
    return out


class GridTooLarge(C.ConfigError):
    """A train call whose estimated memory is above :func:`memory_limit`: one line with the
    estimate and the limit (the CLI's exit 2)."""

    def __init__(self, message: str):
        self.field, self.value, self.allowed = "--sweep", None, message
        ValueError.__init__(self, message)


MEMORY_LIMIT_ENV = "JAXATTN_MEMORY_LIMIT"  # bytes (suffix K, M, G allowed); default: half of RAM
MEMORY_FRACTION = 0.5


def memory_limit() -> tuple[int, str]:
    """``(bytes, where from)``: ``$JAXATTN_MEMORY_LIMIT`` if set (a finite number of bytes
    > 0, suffix K, M or G allowed), else half of this machine's physical memory."""
    text = os.environ.get(MEMORY_LIMIT_ENV, "").strip()
    if text:
        scale = {"K": 2**10, "M": 2**20, "G": 2**30}.get(text[-1:].upper(), 1)
        number = text[:-1] if scale > 1 else text
        try:
            limit = float(number) * scale
        except ValueError:
            limit = math.nan
        if not (math.isfinite(limit) and limit >= 1):
            raise C.ConfigError(
                MEMORY_LIMIT_ENV, text, "must be bytes, a finite number > 0, e.g. 8G"
            )
        return int(limit), f"{MEMORY_LIMIT_ENV}={text}"
    total = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    return int(total * MEMORY_FRACTION), f"half of this machine's {gb(total)}"


def gb(n: float) -> str:
    """``n`` bytes as a short text: GB, or MB below a quarter of a GB."""
    return f"{n / 2**30:.2f} GB" if n >= 2**28 else f"{n / 2**20:.1f} MB"


def estimate_memory(
    layers: L.Layers, *, points: int, sets: int, learners: int, runs: int, trials: int,
    chunk: int, steps: int, snapshots: int,
) -> dict[str, int]:  # fmt: skip
    """Bytes a train call holds, by part: ``tables`` (S x W x L x cells x A x 4 bytes summed
    over the layers, on the devices, and the host copy of the final tables), ``snapshots``
    (one host copy of the tables per snapshot trial), ``chunk`` (one chunk's draws: task noise
    and choice uniforms, float32, and its success and finiteness outputs) and ``success`` (the
    host's success bool [W, S, runs, trials]); ``total`` is their sum."""
    one = sum(points * sets * learners * cells * layers.n_actions * 4 for cells in layers.sizes)
    draws = chunk * sets * steps * (2 * points + learners) * 4
    est = {
        "tables": 2 * one,
        "snapshots": snapshots * one,
        "chunk": draws + chunk * sets * points * runs * 2,
        "success": points * sets * runs * trials,
    }
    est["total"] = sum(est.values())
    # where each part lives: on the devices one copy of the tables and the chunk; on the host
    # the final copy of the tables, the snapshots and the success (the same memory on a CPU)
    est["device"] = one + est["chunk"]
    est["host"] = est["total"] - est["device"]
    return est


def device_memory() -> tuple[int, int, str] | None:
    """``(bytes each, devices, what they are)`` of the accelerators a train call would use (its
    allocator's limit), or None where the devices are the host's CPU."""
    devices = jax.local_devices()
    if devices[0].platform == "cpu":
        return None
    stats = devices[0].memory_stats() or {}
    limit = stats.get("bytes_limit")
    if not limit:
        return None
    return int(limit), len(devices), f"{devices[0].device_kind}'s memory"


def check_memory(est: dict[str, int], points: int) -> None:
    """Refuse (:class:`GridTooLarge`) a train call whose estimate is above the limit: on a CPU
    all of it against :func:`memory_limit`; with accelerators, what lives on the devices
    (spread over them) against each device's memory (:func:`device_memory`) and what lives on
    the host against :func:`memory_limit`."""
    limit, source = memory_limit()
    parts = {k: v for k, v in est.items() if k not in ("total", "device", "host")}
    what, fewer = "the run needs", "fewer sets or checkpoint.trials"
    if points > 1:
        what, fewer = f"--sweep: {points} grid points need", f"sweep fewer values, or {fewer}"
    accelerators = device_memory() if "device" in est else None
    if accelerators is None:
        need, on = est["total"], ""
    else:
        each, n, kind = accelerators
        per_device = -(-est["device"] // n)
        if per_device > each:
            raise GridTooLarge(
                f"{what} about {gb(per_device)} on each of {n} device(s) (tables "
                f"{gb(parts['tables'] // 2 / n)}, chunk {gb(parts['chunk'] / n)}), above the "
                f"{gb(each)} of {kind}: fewer sets, or a smaller run.chunk"
            )
        need, on = est["host"], " on the host"
        parts = {"tables": parts["tables"] // 2, "snapshots": parts["snapshots"],
                 "success": parts["success"]}  # fmt: skip
    if need <= limit:
        return
    text = ", ".join(f"{k} {gb(v)}" for k, v in parts.items())
    raise GridTooLarge(
        f"{what} about {gb(need)}{on} ({text}), above the memory limit {gb(limit)} "
        f"({source}; {MEMORY_LIMIT_ENV}=BYTES sets it): {fewer}"
    )


def estimate_disk(batch: Batch, *, sets: int, trials: int, snapshots: int,
                  train_state: bool = True) -> dict[str, int]:  # fmt: skip
    """Bytes a run of ``batch`` writes at most (orbax compresses the tables), by kind of file:
    ``snapshots`` (float32 tables of every
    learner, set and sweep value, per snapshot trial), ``train_state`` (the newest and the one
    before: tables and success bits), ``metrics`` (``metrics.json``: two curves of ``trials``
    numbers per run and sweep value, about 20 bytes a number) and ``figures`` (about 0.4 MB a
    folder); ``total`` their sum."""
    layers, points = batch.layers, _points(batch)
    runs = len(batch.names) + len(batch.task.references)
    one = sum(points * sets * len(batch.names) * c * layers.n_actions * 4 for c in layers.sizes)
    est = {
        "snapshots": snapshots * one,
        "train_state": 2 * (one + points * sets * runs * -(-trials // 8)) if train_state else 0,
        "metrics": points * runs * 2 * trials * 20,
        "figures": points * 400_000,
    }
    est["total"] = sum(est.values())
    return est


def disk_line(est: dict[str, int], snapshots: int, out) -> str:
    """What a run will write, as the line the command prints before it starts."""
    one = est["snapshots"] // snapshots if snapshots else 0
    parts = [f"snapshots {snapshots} x {gb(one)}" if snapshots else "no snapshots",
             f"train state 2 x {gb(est['train_state'] / 2)}", f"metrics.json {gb(est['metrics'])}",
             f"figures {gb(est['figures'])}"]  # fmt: skip
    return f"writes at most about {gb(est['total'])} into {out} ({', '.join(parts)})"


class Batch(NamedTuple):
    """What the trainer takes, built from configs: the static ``task`` and its ``layers``;
    ``tparams`` (leaves [W, ...]) and ``lparams`` (leaves [W, L, ...]), one row per config (a
    sweep value or grid point); the learners' ``names``."""

    task: Any
    layers: L.Layers
    tparams: Any
    lparams: L.LearnerParams
    names: tuple[str, ...]


def build_batch(task, cfgs: Sequence, task_params, learners=None) -> Batch:
    """The one builder of a batch: ``task`` (static, shared by every config), the traced
    ``task_params(cfg)`` of each config of ``cfgs`` and its learners ``learners(cfg, n_layers)``
    (default: :func:`learner_params` of ``cfg.learner``), stacked along the sweep axis W."""
    learners = learners or (lambda c, n: learner_params(c.learner, n))
    layers = L.Layers.of(task)
    # NumPy throughout: the trainer puts them on its devices. Eager jnp stacking compiles a
    # small program per leaf, and even jnp.asarray compiles one per dtype and shape.
    tparams = jax.tree.map(lambda *xs: np.stack([np.asarray(x) for x in xs]),
                           *[task_params(c) for c in cfgs])  # fmt: skip
    lps = [learners(c, layers.n_layers) for c in cfgs]
    lparams = jax.tree.map(
        lambda *xs: np.stack([np.asarray(x) for x in xs]), *map(L.stack_learners, lps)
    )
    return Batch(task, layers, tparams, lparams, tuple(lps[0]))


def check_static(cfg, cfgs: Sequence, sweepable) -> None:
    """Refuse configs that differ from ``cfg`` in a field outside ``sweepable`` (a static
    field: one compiled call trains them all)."""
    for c in cfgs:
        static = [
            f
            for f in C.field_names(cfg)
            if f not in sweepable and C.get_field(c, f) != C.get_field(cfg, f)
        ]
        if static:
            raise ValueError(f"train_configs: {static[0]} differs between configs (static)")


def batch_memory(batch: Batch, *, sets: int, trials: int, chunk: int, snapshots: int = 0,
                 start_trial: int = 0) -> dict[str, int]:  # fmt: skip
    """:func:`estimate_memory` of training ``batch``'s runs on ``sets`` sets."""
    return estimate_memory(
        batch.layers, points=_points(batch), sets=sets, learners=len(batch.names),
        runs=len(batch.names) + len(batch.task.references), trials=trials - start_trial,
        chunk=min(chunk, trials), steps=batch.task.max_steps, snapshots=snapshots,
    )  # fmt: skip


def _points(batch: Batch) -> int:
    """The sweep values (grid points) of a batch: the length of its W axis."""
    return int(np.shape(jax.tree.leaves(batch.lparams)[0])[0])


def train_batch(batch: Batch, *, sets: int, trials: int, seed: int, chunk: int,
                snapshot_trials=(), **kwargs) -> TrainResult:  # fmt: skip
    """Train ``batch`` in one compiled call (:func:`jaxattn.trainer.train.train`), refused
    first (:class:`GridTooLarge`) when its memory estimate is above :func:`memory_limit`.
    ``kwargs`` go to ``train`` (``set_ids``, ``on_chunk``, ``tables``, ``start_trial``, ...);
    with ``set_ids``, the run has those sets (``sets`` is their number)."""
    if kwargs.get("set_ids") is not None:  # the sets named, however many the config has
        sets = len(kwargs["set_ids"])
    start = kwargs.get("start_trial", 0)
    est = batch_memory(batch, sets=sets, trials=trials, chunk=chunk,
                       snapshots=len(snapshot_trials), start_trial=start)  # fmt: skip
    check_memory(est, _points(batch))
    kwargs.setdefault("options", CompileOptions(cpu_compiler_options=FAST_CPU_COMPILE))
    return train(*batch, sets=sets, trials=trials, seed=seed, chunk=chunk,
                 snapshot_trials=snapshot_trials, **kwargs)  # fmt: skip


def build_capture(cfg: C.CaptureExperiment, sweep: tuple[str, Sequence] | None = None) -> Batch:
    """The :class:`Batch` of a capture config and sweep.

    The sweep may only change traced fields (``config.SWEEPABLE``): the static task and mesh
    are those of ``cfg``.
    """
    return build_configs(cfg, sweep_configs(cfg, sweep))


def build_configs(cfg: C.CaptureExperiment, cfgs: Sequence[C.CaptureExperiment]) -> Batch:
    """:func:`build_capture` for any list of configs that differ from ``cfg`` only in traced
    fields (a grid over several fields, e.g. ``jaxattn reproduce depth``'s sigma2 x n): one
    sweep value per config, all trained in one compiled call."""
    task = capture_task(cfg.task, cfg.learner.layers)
    return build_batch(task, cfgs, lambda c: capture_params(c.task))


def train_capture(
    cfg: C.CaptureExperiment, sweep: tuple[str, Sequence] | None = None, **kwargs
) -> TrainResult:
    """Validate ``cfg`` and train every set x learner (x sweep value) of it in one compiled call.

    ``kwargs`` go to :func:`jaxattn.trainer.train.train` (``set_ids``, ``chunk``, ``on_chunk``,
    ...).
    """
    cfg = C.validate(C.resolve(cfg))
    return train_configs(cfg, sweep_configs(cfg, sweep), **kwargs)


def train_configs(
    cfg: C.CaptureExperiment, cfgs: Sequence[C.CaptureExperiment], **kwargs
) -> TrainResult:
    """Train the configs ``cfgs`` (traced variations of ``cfg``, see :func:`build_configs`) as
    the sweep values of one compiled call; sets, trials, seed and snapshots are ``cfg``'s.
    A call whose memory estimate is above :func:`memory_limit` is refused before anything
    compiles (:class:`GridTooLarge`)."""
    cfg = C.validate(C.resolve(cfg))
    for c in cfgs:
        C.validate(c)
    check_static(cfg, cfgs, C.SWEEPABLE)
    return train_run(cfg, build_configs(cfg, cfgs), **kwargs)


def train_run(cfg, batch: Batch, **kwargs) -> TrainResult:
    """:func:`train_batch` with the sizes, seed, chunk, backend and snapshots of ``cfg``'s
    ``run`` (``trials`` or ``episodes``) and ``checkpoint`` sections; ``kwargs`` override them."""
    run = cfg.run
    kwargs.setdefault("chunk", run.chunk)
    if hasattr(run, "backend"):
        kwargs.setdefault("backend", run.backend)
    checkpoint = getattr(cfg, "checkpoint", None)
    kwargs.setdefault("snapshot_trials", getattr(checkpoint, "trials", ()))
    trials = run.trials if hasattr(run, "trials") else run.episodes
    return train_batch(batch, sets=run.sets, trials=trials, seed=run.seed, **kwargs)


def greedy_success(result: TrainResult, batch: Batch, seed: int, trials: int) -> list[dict]:
    """Each learner's final tables played greedily, learning off, on ``trials`` fresh trials of
    each set (:func:`jaxattn.trainer.evaluate.evaluate_result`): per sweep value,
    ``{"trials", "success": {learner: mean}, "se": {learner: SE}}`` across sets."""
    from jaxattn.core.analysis import mean_se
    from jaxattn.trainer.evaluate import evaluate_result

    ev = evaluate_result(result, *batch[:4], trials=trials, seed=seed)
    out = []
    for w in range(len(result.success)):
        stats = {n: mean_se(ev.per_set(n)[w]) for n in ev.run_names}
        out.append({"trials": trials, "success": {n: m for n, (m, _) in stats.items()},
                    "se": {n: se for n, (_, se) in stats.items()}})  # fmt: skip
    return out
