"""``jaxattn reproduce guiding``: estimator pre-learning and the guiding experiment (Fig. 8).

1. The estimator: random primitives in vmapped worlds for ``estimator.hours`` simulated hours
   (paper: 10), one compiled call; the cell averages are saved with orbax under
   ``DIR/estimator/`` and reused by later runs of the same task and estimator config; its
   quality on held-out episodes goes to ``DIR/estimator.json``.
2. Training: ``sarsa1``, ``sarsa2``, ``proposed`` with the capture task's learner parameters
   (paper) and a ``random`` baseline, all sets in one compiled chunk function — the same trainer
   as the capture task. ``DIR/metrics.json`` (capture schema, trials = episodes),
   ``DIR/fig8.png``, ``DIR/config.json`` (written before compiling) and ``DIR/summary.json``
   (final success ± SE, written last).
"""

from __future__ import annotations

import math
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from tqdm import tqdm

from jaxattn.app import config as C
from jaxattn.core import estimator as E
from jaxattn.core import learners as L
from jaxattn.files import checkpoint as ckpt
from jaxattn.files.outputs import metrics_record, versions, write_json
from jaxattn.files.resume import StateSaver, join_success, prepare_output
from jaxattn.files.summary import summary_rows, write_summary
from jaxattn.tasks import guiding as G
from jaxattn.tasks.guiding.task import (
    GuidingTask,
    estimator_quality,
    fit_estimator,
    random_primitives,
    table2_mesh,
)
from jaxattn.trainer import distributed
from jaxattn.trainer.train import train

MOVING_AVERAGE = 10  # episodes, the window of success_std and of Fig. 8's left panel
LABELS = {
    "sarsa1": "SARSA1 (layer 1: Table II)",
    "sarsa2": "SARSA2 (layer 2: Table II + estimated Ẏ)",
    "proposed": "proposed (layers 1 + 2)",
    "random": "random primitives",
    "scripted": "scripted guiding (true poses, never learns)",
}


def build(cfg: C.GuidingExperiment):
    """``(task, layers, learner params [1, L], names)``."""
    bins = dict(zip(G.OBSERVATION_NAMES, cfg.task.feature_bins, strict=True))
    task = GuidingTask(mesh=table2_mesh(bins, cfg.task.ydot_bins), time_limit=cfg.task.time_limit)
    layers = L.Layers(task.mesh, task.layer_dims, task.n_actions)
    lc = cfg.learner
    learners = L.presets(2, lc.alpha, lc.lam, lc.epsilon, lc.gamma, lc.bias)
    learners["random"] = L.LearnerParams(
        alpha=jnp.zeros(2, jnp.float32),
        lam=jnp.zeros(2, jnp.float32),
        epsilon=jnp.float32(1.0),
        gamma=jnp.float32(lc.gamma),
        bias=jnp.float32(0.0),
    )
    lparams = jax.tree.map(lambda x: x[None], L.stack_learners(learners))
    return task, layers, lparams, tuple(learners)


def snapshot_episodes(episodes: int) -> tuple[int, ...]:
    """Where the diagnosis snapshots the tables: a quarter, half and three quarters in."""
    return tuple(sorted({episodes * k // 4 for k in (1, 2, 3)} - {0, episodes}))


def env_params(cfg: C.GuidingExperiment) -> G.GuidingParams:
    t = cfg.task
    return G.GuidingParams(
        time_limit=t.time_limit,
        reward_overlap=t.reward_overlap,
        reward_toward=t.reward_toward,
        reward_success=t.reward_success,
    )


def estimator_segments(cfg: C.GuidingExperiment) -> int:
    """Segments (1 s) per world so that all worlds together run ``hours`` of simulated time."""
    seconds = G.segment_seconds(env_params(cfg))
    return math.ceil(cfg.estimator.hours * 3600 / (seconds * cfg.estimator.worlds) - 1e-9)


def estimator_identity(cfg: C.GuidingExperiment) -> dict:
    """The config fields the estimator depends on (the rewards are not among them)."""
    d = C.to_dict(cfg)
    task = {k: v for k, v in d["task"].items() if not k.startswith("reward_")}
    return {"task": task, "estimator": d["estimator"]}


def estimator_table(cfg: C.GuidingExperiment, folder: Path):
    """Load the pre-learned estimator from ``folder`` if it was made by this config, else fill
    it and save it. Returns ``(table [cells1, A] with NaN where unseen, report dict)``."""
    task, _, _, _ = build(cfg)
    ident = estimator_identity(cfg)
    path = Path(folder) / "estimator"
    if path.exists():
        try:
            saved = ckpt.load(path, expect_config=ident)
            return saved.arrays["table"], saved.meta["report"]
        except ckpt.CheckpointError:
            pass  # another config's (or a damaged) estimator: make a new one
    env = env_params(cfg)
    e = cfg.estimator
    # The fill runs in chunks of holdout_steps segments (fresh episodes each), so that the
    # held-out check reuses the one compiled function.
    chunks = math.ceil(estimator_segments(cfg) / e.holdout_steps)
    fill = jax.jit(lambda k: random_primitives(task, env, k, e.worlds, e.holdout_steps))
    key = jax.random.key(e.seed)
    t0 = time.perf_counter()
    est = E.init(task.layer1_mesh.size, task.n_actions)
    primitives = 0
    for i in range(chunks):
        samples = fill(jax.random.fold_in(key, 1 + i))
        est = E.merge(est, fit_estimator(task, samples))
        primitives += int(np.asarray(samples["valid"]).sum())  # those that ended in the chunk
    fill_s = time.perf_counter() - t0
    table = np.asarray(E.means(est, default=np.nan))
    held_out = fill(jax.random.fold_in(key, 0))  # a key no fill chunk used
    seconds_per_world = chunks * e.holdout_steps * G.segment_seconds(env)
    report = {
        "simulated_hours": e.worlds * seconds_per_world / 3600,
        "worlds": e.worlds,
        "seconds_per_world": seconds_per_world,
        "primitives": primitives,
        "samples_used": int(np.asarray(est.counts).sum()),
        "cells_seen": int((np.asarray(est.counts).sum(axis=1) > 0).sum()),
        "cells": int(table.shape[0]),
        "cell_actions_seen": int((np.asarray(est.counts) > 0).sum()),
        "fill_s_compile_included": fill_s,
        "held_out": estimator_quality(table, held_out),
    }
    ckpt.save(
        path,
        {"table": table, "counts": np.asarray(est.counts)},
        {"kind": "estimator", "config": ident, "report": report, "versions": versions()},
    )
    return table, report


def identity(cfg: C.GuidingExperiment) -> dict:
    return {"task": "guiding", "config": C.to_dict(cfg), "sweep": None}


def run(
    cfg: C.GuidingExperiment,
    out: Path,
    progress: bool = True,
    force: bool = False,
    resume: bool = False,
    estimator_dir: Path | None = None,
    diagnose_episodes: int = 0,
) -> dict:
    """Pre-learn (or reuse) the estimator, train, then write the files. Returns the metrics.

    With ``diagnose_episodes`` > 0 the tables are also snapshotted at a quarter, half and three
    quarters of the episodes, and ``DIR/diagnosis.json`` gets what they do on that many fresh
    episodes per set and policy (:mod:`experiments.guiding_diagnosis`)."""
    cfg = C.validate_guiding(cfg)
    out = Path(out)
    ident = identity(cfg)
    state = prepare_output(out, ident, force=force, resume=resume, total=cfg.run.episodes)
    task, layers, lparams, names = build(cfg)
    t0 = time.perf_counter()

    def estimator():  # process 0 alone reads (or makes) and writes it; every process gets it
        table, report = estimator_table(cfg, estimator_dir or out)
        write_json(out / "estimator.json", dict(report, config=estimator_identity(cfg)))
        return table

    table = distributed.on_primary(estimator)
    estimator_s = time.perf_counter() - t0

    tparams = task.params(table, env_params(cfg))
    tparams = jax.tree.map(lambda x: jnp.asarray(x)[None], tparams)
    saver = StateSaver(out, ident, cfg.checkpoint.every, state)
    start = state.trial if state else 0

    def on_chunk(p):
        bar.update(p.trial - bar.n)
        saver.maybe_save(p, final=p.trial == cfg.run.episodes)

    with tqdm(
        total=cfg.run.episodes,
        initial=start,
        desc="guiding" + distributed.label(),
        unit="episode",
        disable=not progress,
    ) as bar:
        result = train(
            task,
            layers,
            tparams,
            lparams,
            names,
            sets=cfg.run.sets,
            trials=cfg.run.episodes,
            seed=cfg.run.seed,
            chunk=cfg.run.chunk,
            on_chunk=on_chunk,
            tables=state.tables if state else None,
            start_trial=start,
            snapshot_trials=snapshot_episodes(cfg.run.episodes) if diagnose_episodes else (),
        )
    # Process 0 writes the files; the others wait for it, and fail if it fails.
    diagnose = (task, layers, tparams, lparams, diagnose_episodes)
    return distributed.on_primary(_write, cfg, out, state, result, estimator_s, diagnose)


def _write(cfg, out, state, result, estimator_s, diagnose) -> dict:
    from jaxattn.figures import plots

    task, layers, tparams, lparams, diagnose_episodes = diagnose
    start = state.trial if state else 0
    success = join_success(state, result.success)
    metrics = metrics_record(
        "guiding", C.to_dict(cfg), cfg.run.sets, cfg.run.episodes, success[0], result,
        MOVING_AVERAGE, start, estimator_s=estimator_s,
    )  # fmt: skip
    write_json(out / "metrics.json", metrics, indent=None)  # long per-trial arrays: compact
    if diagnose_episodes:
        from .guiding_diagnosis import diagnosis

        t0 = time.perf_counter()
        diag = diagnosis(task, layers, tparams, lparams, result.run_names, result,
                         success[0], diagnose_episodes, cfg.run.seed)  # fmt: skip
        diag["eval_s_compile_included"] = time.perf_counter() - t0
        write_json(out / "diagnosis.json", dict(diag, config=C.to_dict(cfg)))
    plots.success_curves(
        success[0],
        result.run_names,
        out / "fig8.png",
        windows=(MOVING_AVERAGE, MOVING_AVERAGE),
        title="guiding task (Fig. 8)",
        xlabel="episode",
        dotted=("random", "scripted"),
        labels=LABELS,
        band="se",
        hide_in_last=("scripted",),
    )
    rows = summary_rows({"": metrics}, unit="episode")
    write_summary(out, "guiding", None, rows)
    return metrics
