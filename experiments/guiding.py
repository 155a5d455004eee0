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
from typing import TYPE_CHECKING

import numpy as np
from tqdm import tqdm

from jaxattn.app import config as C
from jaxattn.app.experiment import EPISODES, SETS, Experiment
from jaxattn.files import checkpoint as ckpt
from jaxattn.files.outputs import metrics_record, versions, write_json
from jaxattn.files.resume import (
    StateSaver,
    join_success,
    prepare_output,
    release_output,
    seal_output,
)
from jaxattn.files.summary import summary_rows, write_summary
from jaxattn.trainer import distributed

# The arena and the learners import JAX: imported where used, so that the command line reads
# this module's EXPERIMENT without importing JAX.
if TYPE_CHECKING:
    from jaxattn.core import learners as L
    from jaxattn.tasks.guiding.task import GuidingTask

MOVING_AVERAGE = 10  # episodes, the window of success_std and of Fig. 8's left panel
LAYER_NAMES = ("Table II", "Table II + estimated Ẏ")
OTHERS = {"random": "random primitives", "scripted": "scripted guiding (true poses, never learns)"}


def task_of(cfg: C.GuidingExperiment) -> GuidingTask:
    """The static guiding task of a config: its Table II mesh and time limit."""
    from jaxattn.tasks import guiding as G
    from jaxattn.tasks.guiding.task import GuidingTask, table2_mesh

    bins = dict(zip(G.OBSERVATION_NAMES, cfg.task.feature_bins, strict=True))
    return GuidingTask(mesh=table2_mesh(bins, cfg.task.ydot_bins), time_limit=cfg.task.time_limit)


def learners(cfg: C.GuidingExperiment, n_layers: int) -> dict[str, L.LearnerParams]:
    """The learner presets and a ``random`` baseline (random primitives, never learning)."""
    from jaxattn.app.runs import learner_params
    from jaxattn.core import learners as L

    out = learner_params(cfg.learner, n_layers)
    out["random"] = L.LearnerParams(
        alpha=np.zeros(n_layers, np.float32), lam=np.zeros(n_layers, np.float32),
        epsilon=np.float32(1.0), gamma=np.float32(cfg.learner.gamma), bias=np.float32(0.0),
    )  # fmt: skip
    return out


def build(cfg: C.GuidingExperiment, table=None):
    """The :class:`~jaxattn.app.runs.Batch` of a config, with the estimator's ``table`` in the
    task params (none: a table of NaN, the shapes alone)."""
    from jaxattn.app.runs import build_batch

    task = task_of(cfg)
    if table is None:
        table = np.full((task.layer1_mesh.size, task.n_actions), np.nan, np.float32)
    return build_batch(task, [cfg], lambda c: task.params(table, env_params(c)), learners)


def prepare(cfg: C.GuidingExperiment) -> C.GuidingExperiment:
    """Check every field of the guiding experiment before anything compiles."""
    t = cfg.task
    if not (isinstance(t.feature_bins, tuple) and len(t.feature_bins) == 7):
        raise C.ConfigError(
            "task.feature_bins", t.feature_bins, "must have 7 values, one per Table II feature"
        )
    C.check_fields(t, "task")
    C.validate_learner(cfg.learner, allowed_layers=(2,))  # the guiding task has two layers
    for name in ("estimator", "run", "checkpoint"):
        C.check_fields(getattr(cfg, name), name)
    return cfg


def snapshot_episodes(episodes: int) -> tuple[int, ...]:
    """Where the diagnosis snapshots the tables: a quarter, half and three quarters in."""
    return tuple(sorted({episodes * k // 4 for k in (1, 2, 3)} - {0, episodes}))


def env_params(cfg: C.GuidingExperiment):
    """The arena's :class:`~jaxattn.tasks.guiding.GuidingParams` of a config."""
    from jaxattn.tasks import guiding as G

    t = cfg.task
    return G.GuidingParams(
        time_limit=t.time_limit,
        reward_overlap=t.reward_overlap,
        reward_toward=t.reward_toward,
        reward_success=t.reward_success,
    )


def estimator_segments(cfg: C.GuidingExperiment) -> int:
    """Segments (1 s) per world so that all worlds together run ``hours`` of simulated time."""
    from jaxattn.tasks import guiding as G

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
    import jax

    from jaxattn.core import estimator as E
    from jaxattn.tasks import guiding as G
    from jaxattn.tasks.guiding.task import estimator_quality, fit_estimator, random_primitives

    task = task_of(cfg)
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


def run(
    cfg: C.GuidingExperiment,
    out: Path,
    progress: bool = True,
    force: bool = False,
    resume: bool = False,
    estimator_dir: Path | None = None,
    diagnose_episodes: int = 0,
    sweep=None,
) -> dict:
    """Pre-learn (or reuse) the estimator, train, then write the files. Returns the metrics.

    With ``diagnose_episodes`` > 0 the tables are also snapshotted at a quarter, half and three
    quarters of the episodes, and ``DIR/diagnosis.json`` gets what they do on that many fresh
    episodes per set and policy (:mod:`experiments.guiding_diagnosis`)."""
    cfg = prepare(cfg)
    out = Path(out)
    ident = EXPERIMENT.identity(cfg)
    state = prepare_output(out, ident, force=force, resume=resume, total=cfg.run.episodes)
    try:
        return _train_and_write(cfg, out, ident, state, estimator_dir, diagnose_episodes, progress)
    finally:
        release_output(out)


def _train_and_write(cfg, out, ident, state, estimator_dir, diagnose_episodes, progress) -> dict:
    """:func:`run` once its folder is held."""
    from jaxattn.app.runs import train_run
    from jaxattn.trainer.options import DEFAULT

    t0 = time.perf_counter()

    def estimator():  # process 0 alone reads (or makes) and writes it; every process gets it
        table, report = estimator_table(cfg, estimator_dir or out)
        write_json(out / "estimator.json", dict(report, config=estimator_identity(cfg)))
        return table

    table = distributed.on_primary(estimator)
    estimator_s = time.perf_counter() - t0

    batch = build(cfg, table)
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
        result = train_run(
            cfg, batch, on_chunk=on_chunk, tables=state.tables if state else None,
            start_trial=start, options=DEFAULT,  # -O2: the arena's step is faster at -O2
            snapshot_trials=snapshot_episodes(cfg.run.episodes) if diagnose_episodes else (),
        )  # fmt: skip
    # Process 0 writes the files; the others wait for it, and fail if it fails.
    diagnose = (*batch[:4], diagnose_episodes)
    return distributed.on_primary(_write, cfg, out, state, result, estimator_s, diagnose)


def _write(cfg, out, state, result, estimator_s, diagnose) -> dict:
    from jaxattn.figures import plots
    from jaxattn.figures.labels import learner_labels

    labels = learner_labels(2, LAYER_NAMES, OTHERS)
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
        labels=labels,
        band="se",
        hide_in_last=("scripted",),
    )
    rows = summary_rows({"": metrics}, unit="episode")
    write_summary(out, "guiding", None, rows)
    seal_output(out)
    return metrics


EXPERIMENT = Experiment(
    name="guiding",
    order=4,  # in `jaxattn reproduce all`
    summary="Fig. 8: the guiding task, estimator pre-learning",
    description=(
        "Pre-learn the estimator, then train sarsa1, sarsa2, proposed and random primitives on "
        "the MJX guiding arena; write metrics.json, fig8.png, estimator.json into --out, and "
        "print final success ± SE."
    ),
    config=C.GuidingExperiment,
    prepare=prepare,
    run=run,
    sizes=(SETS, EPISODES),
    resumable=True,
    cluster=True,
    set_example="--set task.time_limit=60 --set learner.epsilon=0.05",
    examples=(
        "jaxattn reproduce guiding --sets 4 --episodes 10 --out results/guiding_quick",
        "jaxattn reproduce guiding --set estimator.hours=1 --out results/guiding_1h",
        "jaxattn reproduce guiding --sets 1000 --out results/guiding_1000",
        "jaxattn reproduce guiding --resume results/guiding",
    ),
)
