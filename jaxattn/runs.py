"""From a config to a trained batch: the glue between :mod:`jaxattn.config` and the trainer.

>>> from jaxattn.config import CaptureExperiment, RunConfig
>>> result = train_capture(CaptureExperiment(run=RunConfig(sets=8, trials=500)))
>>> result.success.shape  # [sweep, sets, sarsa1 sarsa2 proposed reference1 reference2, trials]
(1, 8, 5, 500)
"""

from __future__ import annotations

from collections.abc import Sequence

import jax
import numpy as np

from jaxattn import config as C
from jaxattn import learners as L
from jaxattn.options import FAST_CPU_COMPILE, CompileOptions
from jaxattn.tasks.capture import CaptureParams, CaptureTask
from jaxattn.train import TrainResult, train


def capture_task(tc: C.CaptureConfig, n_layers: int = 2) -> CaptureTask:
    """The static capture task of a config, its observation built for ``n_layers`` layers."""
    return CaptureTask(
        start_gap=tc.start_gap,
        speed=tc.speed,
        dt=tc.dt,
        dx_range=tuple(tc.dx_range),
        dx_cells=tc.dx_cells,
        dy_cells=tc.dy_cells,
        ydot_range=tuple(tc.ydot_range),
        ydot_cells=tc.ydot_cells,
        n_layers=n_layers,
    )


def capture_params(tc: C.CaptureConfig) -> CaptureParams:
    """The traced task parameters of a config, as 0-d NumPy arrays (jitted code takes them)."""
    return CaptureParams(
        robot_radius=tc.robot_radius,
        move=tc.move,
        u0=tc.u0,
        sigma2=tc.sigma2,
        flip_every=tc.flip_every,
        random_start_sign=tc.random_start_sign,
    ).as_numpy()


def learner_params(lc: C.LearnerConfig, n_layers: int) -> dict[str, L.LearnerParams]:
    """The config's learner presets, as NumPy arrays (:func:`jaxattn.learners.presets`)."""
    return L.presets(n_layers, lc.alpha, lc.lam, lc.epsilon, lc.gamma, lc.bias, numpy=True)


def sweep_configs(
    cfg: C.CaptureExperiment, sweep: tuple[str, Sequence] | None
) -> list[C.CaptureExperiment]:
    """One config per sweep value (or just ``cfg``)."""
    if sweep is None:
        return [cfg]
    name, values = sweep
    return [C.set_field(cfg, name, v) for v in values]


def build_capture(cfg: C.CaptureExperiment, sweep: tuple[str, Sequence] | None = None):
    """``(task, layers, tparams [W], lparams [W, L], learner names)`` for a config and sweep.

    The sweep may only change traced fields (``config.SWEEPABLE``): the static task and mesh
    are those of ``cfg``.
    """
    return build_configs(cfg, sweep_configs(cfg, sweep))


def build_configs(cfg: C.CaptureExperiment, cfgs: Sequence[C.CaptureExperiment]):
    """:func:`build_capture` for any list of configs that differ from ``cfg`` only in traced
    fields (a grid over several fields, e.g. ``jaxattn reproduce depth``'s sigma2 x n): one
    sweep value per config, all trained in one compiled call."""
    task = capture_task(cfg.task, cfg.learner.layers)
    layers = L.Layers(task.mesh, task.layer_dims, task.n_actions)
    tps = [capture_params(c.task) for c in cfgs]
    # NumPy throughout: the trainer puts them on its devices. Eager jnp stacking compiles a
    # small program per leaf, and even jnp.asarray compiles one per dtype and shape.
    tparams = jax.tree.map(lambda *xs: np.stack(xs), *tps)
    lps = [learner_params(c.learner, layers.n_layers) for c in cfgs]
    names = tuple(lps[0])
    lparams = jax.tree.map(lambda *xs: np.stack(xs), *map(L.stack_learners, lps))
    return task, layers, tparams, lparams, names


def train_capture(
    cfg: C.CaptureExperiment, sweep: tuple[str, Sequence] | None = None, **kwargs
) -> TrainResult:
    """Validate ``cfg`` and train every set x learner (x sweep value) of it in one compiled call.

    ``kwargs`` go to :func:`jaxattn.train.train` (``set_ids``, ``chunk``, ``on_chunk``, ...).
    """
    cfg = C.validate(C.resolve(cfg))
    return train_configs(cfg, sweep_configs(cfg, sweep), **kwargs)


def train_configs(
    cfg: C.CaptureExperiment, cfgs: Sequence[C.CaptureExperiment], **kwargs
) -> TrainResult:
    """Train the configs ``cfgs`` (traced variations of ``cfg``, see :func:`build_configs`) as
    the sweep values of one compiled call; sets, trials, seed and snapshots are ``cfg``'s."""
    cfg = C.validate(C.resolve(cfg))
    for c in cfgs:
        C.validate(c)
        static = [
            f
            for f in C.field_names(cfg)
            if f not in C.SWEEPABLE and C.get_field(c, f) != C.get_field(cfg, f)
        ]
        if static:
            raise ValueError(f"train_configs: {static[0]} differs between configs (static)")
    task, layers, tparams, lparams, names = build_configs(cfg, cfgs)
    kwargs.setdefault("chunk", cfg.run.chunk)
    kwargs.setdefault("backend", cfg.run.backend)
    kwargs.setdefault("snapshot_trials", cfg.checkpoint.trials)
    kwargs.setdefault("options", CompileOptions(cpu_compiler_options=FAST_CPU_COMPILE))
    return train(
        task,
        layers,
        tparams,
        lparams,
        names,
        sets=cfg.run.sets,
        trials=cfg.run.trials,
        seed=cfg.run.seed,
        **kwargs,
    )
