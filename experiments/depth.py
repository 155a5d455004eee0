"""``jaxattn reproduce depth``: when does attentive depth pay? A (sigma^2, n) phase diagram.

Every cell of the grid SIGMA2 x FLIP_EVERY is one sweep value of ONE compiled train call: the
K = 3 learners (``sarsa1``, ``sarsa2``, ``sarsa3``, ``proposed``, ``proposed2``) and both
references run on every cell, every set meeting the same agents in all of them (common random
numbers per set and trial). Writes into the output folder:

``depth.json``::

    {"sets": S, "trials": T, "window": w, "config": {...}, "timing": {...}, "versions": {...},
     "cells": [{"sigma2": s, "n": n,
                "final_success": {name: mean}, "final_se": {name: se},
                "best_single": "sarsaK",
                "differences": {"proposed - best single": {"value": d, "se": se},
                                "proposed - proposed2": {...},
                                "proposed2 - best single": {...},
                                "reference2 - reference1": {...}},
                "trials_to_reference1": {name: t or null}}, ...]}

and ``depth.png`` (the three learner differences and the reference gap as heatmaps over
(sigma^2, n); cells where |difference| > 3 SE are outlined).

Definitions (chosen before looking at which learner wins, README "When does attentive depth
pay?"):
  * a set's final success is its mean success over the last ``window = ceil(T / 10)`` trials
    (``final_success`` of ``metrics.json``); ``final_se`` is the standard error of the mean over
    sets (ddof 1);
  * a paired difference A - B is the mean over sets of the per-set difference of final
    successes (A and B met the same agents), its SE the per-set differences' standard error;
  * "best single" is the single-layer SARSA with the highest mean final success in that cell
    (picking the best of three after the fact favours it: a conservative comparison);
  * trials to reference 1: the first trial (from trial ``window`` on) at which the
    ``window``-trial trailing moving average of the learner's success (mean over sets) reaches
    reference 1's mean success over all trials and sets (reference 1 does not learn); null if it
    never does.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
from tqdm import tqdm

from jaxattn.app import config as C
from jaxattn.core import defaults as D
from jaxattn.core.analysis import moving_average
from jaxattn.files.outputs import read_json, timing_record, versions, write_json
from jaxattn.files.resume import prepare_output
from jaxattn.trainer import distributed

# The grid (chosen): six sigma^2 from 0.01 to 0.3, roughly evenly spaced in log sigma^2 and
# holding the paper's 0.15 and the 0.0225 where our reproduction saw depth pay; n = 1 (paper),
# 2 and 3 (docs/spec.md §2.1).
SIGMA2 = (0.01, 0.0225, 0.05, 0.1, 0.15, 0.3)
FLIP_EVERY = (1, 2, 3)
SINGLES = ("sarsa1", "sarsa2", "sarsa3")
DIFFERENCES = (
    ("proposed - best single", "proposed", "best"),
    ("proposed - proposed2", "proposed", "proposed2"),
    ("proposed2 - best single", "proposed2", "best"),
)
REFERENCE_GAP = "reference2 - reference1"
# Default size (chosen by the standard error it buys within 10 minutes on the 2-core CPU;
# README "When does attentive depth pay?").
SETS = D.DEPTH_SETS
TRIALS = D.DEPTH_TRIALS


def default_config(sets: int = SETS, trials: int = TRIALS) -> C.CaptureExperiment:
    """The depth experiment's base config: three layers, the paper's learner values."""
    cfg = C.CaptureExperiment(
        learner=C.LearnerConfig(layers=3),
        run=C.RunConfig(sets=sets, trials=trials),
        checkpoint=C.CheckpointConfig(trials=(trials,)),
    )
    return C.resolve(cfg)


def grid_configs(cfg: C.CaptureExperiment, sigma2=SIGMA2, flip_every=FLIP_EVERY) -> list:
    """One config per cell, n-major: ``[(s, n) for n in flip_every for s in sigma2]``."""
    return [
        C.set_field(C.set_field(cfg, "task.sigma2", s), "task.flip_every", n)
        for n in flip_every
        for s in sigma2
    ]


def identity(cfg: C.CaptureExperiment, sigma2=SIGMA2, flip_every=FLIP_EVERY) -> dict:
    return {
        "task": "depth",
        "config": C.to_dict(cfg),
        "grid": {"task.sigma2": list(sigma2), "task.flip_every": list(flip_every)},
    }


def _se(x: np.ndarray) -> float:
    return float(x.std(ddof=1) / math.sqrt(x.size)) if x.size > 1 else float("nan")


def trials_to_reach(success: np.ndarray, level: float, window: int) -> int | None:
    """First trial t (1-based, t >= ``window``: full windows only) whose trailing
    ``window``-trial moving average of the mean over sets of ``success`` [sets, trials] is
    >= ``level``; None if none is."""
    ma = moving_average(np.asarray(success, np.float64).mean(axis=0), window)
    hit = np.flatnonzero(ma[window - 1 :] >= level)
    return int(hit[0]) + window if hit.size else None


def cell_record(sigma2: float, n: int, success: np.ndarray, names) -> dict:
    """One grid cell of ``depth.json`` from its success bool [sets, runs, trials]."""
    names = list(names)
    trials = success.shape[-1]
    window = max(1, math.ceil(trials / 10))
    per_set = np.asarray(success[..., -window:], np.float64).mean(axis=-1)  # [sets, runs]
    final = {name: float(per_set[:, i].mean()) for i, name in enumerate(names)}
    final_se = {name: _se(per_set[:, i]) for i, name in enumerate(names)}
    best = max(SINGLES, key=lambda s: final[s])
    col = {name: per_set[:, i] for i, name in enumerate(names)}
    col["best"] = col[best]
    diffs = {}
    for label, a, b in DIFFERENCES + ((REFERENCE_GAP, "reference2", "reference1"),):
        d = col[a] - col[b]
        diffs[label] = {"value": float(d.mean()), "se": _se(d)}
    ref1 = float(np.asarray(success[:, names.index("reference1")], np.float64).mean())
    learners = [x for x in names if not x.startswith("reference")]
    reach = {
        name: trials_to_reach(success[:, names.index(name)], ref1, window) for name in learners
    }
    return {
        "sigma2": float(sigma2),
        "n": int(n),
        "final_success": final,
        "final_se": final_se,
        "best_single": best,
        "differences": diffs,
        "reference1_mean": ref1,
        "trials_to_reference1": reach,
    }


def finished(out: Path, cfg: C.CaptureExperiment, sigma2=SIGMA2, flip_every=FLIP_EVERY) -> bool:
    """``out/depth.json`` holds a finished run of this config and grid."""
    data = read_json(Path(out) / "depth.json")
    if not isinstance(data, dict):
        return False
    ident = identity(C.resolve(cfg), sigma2, flip_every)
    return data.get("config") == ident["config"] and data.get("grid") == ident["grid"]


def run(
    cfg: C.CaptureExperiment,
    out: Path,
    progress: bool = True,
    force: bool = False,
    sigma2=SIGMA2,
    flip_every=FLIP_EVERY,
) -> dict:
    """Train the whole grid in one compiled call, then write ``depth.json`` and ``depth.png``.
    Returns the ``depth.json`` record. (No resumable train state: the default size takes a
    few minutes, and a state of every run's three tables would be hundreds of MB.)"""
    from jaxattn.app.runs import train_configs
    from jaxattn.figures import plots

    cfg = C.validate(C.resolve(cfg))
    if cfg.learner.layers != 3:
        raise C.ConfigError("learner.layers", cfg.learner.layers, "the depth experiment needs 3")
    cfgs = [C.validate(c) for c in grid_configs(cfg, sigma2, flip_every)]
    out = Path(out)
    ident = identity(cfg, sigma2, flip_every)
    prepare_output(out, ident, force=force, resume=False)

    def on_chunk(p):
        bar.update(p.trial - bar.n)

    label = f"depth ({len(sigma2)} σ² x {len(flip_every)} n)" + distributed.label()
    with tqdm(total=cfg.run.trials, desc=label, unit="trial", disable=not progress) as bar:
        result = train_configs(cfg, cfgs, on_chunk=on_chunk, snapshot_trials=())
    success = result.success  # [W, S, runs, T]
    cells = [
        cell_record(c.task.sigma2, c.task.flip_every, success[w], result.run_names)
        for w, c in enumerate(cfgs)
    ]
    record = {
        "sets": cfg.run.sets,
        "trials": cfg.run.trials,
        "window": max(1, math.ceil(cfg.run.trials / 10)),
        "names": list(result.run_names),
        "grid": ident["grid"],
        "config": C.to_dict(cfg),
        "cells": cells,
        "timing": timing_record(result),
        "versions": versions(),
    }

    def write():  # process 0 alone; the others wait for it, and fail if it fails
        write_json(out / "depth.json", record)
        plots.depth_diagram(record, out / "depth.png")

    distributed.on_primary(write)
    return record
