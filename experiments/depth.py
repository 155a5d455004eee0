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

from pathlib import Path

import numpy as np
from tqdm import tqdm

from jaxattn.app import config as C
from jaxattn.app.experiment import Experiment
from jaxattn.core import defaults as D
from jaxattn.core.analysis import (
    final_window,
    mean_se,
    moving_average,
    paired_difference,
    per_set_final,
)
from jaxattn.files import run_folder
from jaxattn.files.outputs import read_json, timing_record, versions
from jaxattn.files.resume import output_folder, write_record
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


def prepare(cfg: C.CaptureExperiment) -> C.CaptureExperiment:
    """Resolve and check a config of the depth experiment (three layers; its snapshot at the
    last trial follows ``run.trials``)."""
    cfg = C.resolve(cfg)
    if isinstance(cfg.run.trials, int):
        cfg = C.set_field(cfg, "checkpoint.trials", (cfg.run.trials,))
    cfg = C.validate(cfg)
    if cfg.learner.layers != 3:
        raise C.ConfigError("learner.layers", cfg.learner.layers, "the depth experiment needs 3")
    return cfg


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
    window = final_window(success.shape[-1])
    per_set = per_set_final(success)  # [sets, runs]
    col = {name: per_set[:, i] for i, name in enumerate(names)}
    final = {name: mean_se(x)[0] for name, x in col.items()}
    final_se = {name: mean_se(x)[1] for name, x in col.items()}
    best = max(SINGLES, key=lambda s: final[s])
    col["best"] = col[best]
    diffs = {}
    for label, a, b in DIFFERENCES + ((REFERENCE_GAP, "reference2", "reference1"),):
        diffs[label] = paired_difference(col[a], col[b])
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
    """``out/depth.json`` holds a finished run of this config and grid, every file as sealed."""
    data = read_json(Path(out) / "depth.json")
    if not isinstance(data, dict):
        return False
    ident = identity(C.resolve(cfg), sigma2, flip_every)
    same = data.get("config") == ident["config"] and data.get("grid") == ident["grid"]
    return same and run_folder.damage(out) is None


def run(
    cfg: C.CaptureExperiment,
    out: Path,
    progress: bool = True,
    force: bool = False,
    sigma2=SIGMA2,
    flip_every=FLIP_EVERY,
    sweep=None,
    resume: bool = False,
    greedy: int = 0,
) -> dict:
    """Train the whole grid in one compiled call, then write ``depth.json`` and ``depth.png``.
    Returns the ``depth.json`` record. With ``greedy`` > 0 each cell also holds every
    learner's success with its final tables played greedily on that many fresh trials of
    each set (``greedy_success``, ``greedy_se``; :func:`jaxattn.trainer.evaluate.evaluate_result`).
    (No resumable train state: the default size takes a few minutes, and a state of every
    run's three tables would be hundreds of MB.)"""
    from jaxattn.app.runs import build_configs, greedy_success, train_run

    cfg = C.validate(C.resolve(cfg))
    if cfg.learner.layers != 3:
        raise C.ConfigError("learner.layers", cfg.learner.layers, "the depth experiment needs 3")
    cfgs = [C.validate(c) for c in grid_configs(cfg, sigma2, flip_every)]
    out = Path(out)
    ident = identity(cfg, sigma2, flip_every)
    with output_folder(out, ident, force=force):

        def on_chunk(p):
            bar.update(p.trial - bar.n)

        batch = build_configs(cfg, cfgs)
        label = f"depth ({len(sigma2)} σ² x {len(flip_every)} n)" + distributed.label()
        with tqdm(total=cfg.run.trials, desc=label, unit="trial", disable=not progress) as bar:
            result = train_run(cfg, batch, on_chunk=on_chunk, snapshot_trials=())
        success = result.success  # [W, S, runs, T]
        cells = [
            cell_record(c.task.sigma2, c.task.flip_every, success[w], result.run_names)
            for w, c in enumerate(cfgs)
        ]
        if greedy:  # each cell: the final tables played greedily
            for cell, g in zip(cells, greedy_success(result, batch, cfg.run.seed, greedy),
                               strict=True):  # fmt: skip
                cell.update(
                    greedy_success=g["success"], greedy_se=g["se"], greedy_trials=g["trials"]
                )
        record = {
            "sets": cfg.run.sets,
            "trials": cfg.run.trials,
            "window": final_window(cfg.run.trials),
            "names": list(result.run_names),
            "grid": ident["grid"],
            "config": C.to_dict(cfg),
            "cells": cells,
            "timing": timing_record(result),
            "versions": versions(),
        }

        write_record(out, "depth.json", record, lambda r: depth_diagram(r, out / "depth.png"))
    return record


def depth_diagram(record: dict, path, threshold: float = 3.0) -> Path:
    """Heatmaps over (σ², n) of ``depth.json``'s paired differences, and beside them the gap
    between the references (reference 2 − reference 1, which bounds what knowing u can give).

    Each cell shows ``value ± SE``; a black frame and bold text mark ``|value| > threshold·SE``.
    The three learner differences share one diverging colour scale (red: the first learner is
    better); the reference gap has its own.
    """
    import matplotlib.pyplot as plt
    from matplotlib.patches import Rectangle

    from jaxattn.figures.plots import save

    cells = record["cells"]
    sig = sorted({c["sigma2"] for c in cells})
    ns = sorted({c["n"] for c in cells})
    labels = [k for k in cells[0]["differences"] if not k.startswith("reference")]
    gap_label = next(k for k in cells[0]["differences"] if k.startswith("reference"))

    def grid(label, key):
        g = np.full((len(ns), len(sig)), np.nan)
        for c in cells:
            g[ns.index(c["n"]), sig.index(c["sigma2"])] = c["differences"][label][key]
        return g

    panels = [(label, grid(label, "value"), grid(label, "se")) for label in labels]
    gap = (gap_label, grid(gap_label, "value"), grid(gap_label, "se"))
    lim = max(1e-3, float(np.nanmax([np.nanmax(np.abs(v)) for _, v, _ in panels])))
    fig, axes = plt.subplots(
        1, len(panels) + 1, figsize=(4.4 * (len(panels) + 1), 3.6), layout="constrained"
    )
    for ax, (label, v, se) in zip(axes, panels + [gap], strict=True):
        is_gap = label == gap_label
        if is_gap:
            im = ax.imshow(v, cmap="Greys", vmin=0.0, vmax=max(1e-3, float(np.nanmax(v))))
        else:
            im = ax.imshow(v, cmap="RdBu_r", vmin=-lim, vmax=lim)
        for i in range(len(ns)):
            for j in range(len(sig)):
                if np.isnan(v[i, j]):
                    continue
                strong = abs(v[i, j]) > threshold * se[i, j]
                dark = abs(v[i, j]) > 0.6 * (float(np.nanmax(v)) if is_gap else lim)
                ax.text(
                    j,
                    i,
                    f"{v[i, j]:+.3f}\n±{se[i, j]:.3f}",
                    ha="center",
                    va="center",
                    fontsize=7.5,
                    fontweight="bold" if strong else "normal",
                    color="white" if dark else "black",
                )
                if strong and not is_gap:
                    ax.add_patch(
                        Rectangle((j - 0.47, i - 0.47), 0.94, 0.94, fill=False, ec="k", lw=1.8)
                    )
        ax.set_xticks(range(len(sig)), [f"{s:g}" for s in sig], fontsize=8)
        ax.set_yticks(range(len(ns)), [str(n) for n in ns])
        ax.set_xlabel("σ² [m²] (agent's noise)")
        ax.set_ylabel("n (flip period of u)")
        ax.set_title(label + (" (bound)" if is_gap else ""), fontsize=10)
        fig.colorbar(im, ax=ax, location="bottom", shrink=0.8, label="final success difference")
    fig.suptitle(
        f"When does attentive depth pay? {record['sets']} sets × {record['trials']:,} trials a "
        f"cell; framed, bold: |difference| > {threshold:g} SE (paired over sets)",
        fontsize=10,
    )
    return save(fig, path)


def report(out: Path, record: dict) -> list[str]:
    """The command's last line before the folder: the train call's times."""
    t = record["timing"]
    return [f"compile {t['compile_s']:.1f} s, train {t['run_s']:.1f} s, "
            f"{t['chunk_backend']}, {t['device']}"]  # fmt: skip


_AXIS = "an axis of the depth grid (not settable)"
_FOLLOWS = "follows run.trials in the depth experiment (not settable)"
EXPERIMENT = Experiment(
    name="depth",
    order=2,  # in `jaxattn reproduce all`
    summary="when does attentive depth pay? a (σ², n) phase diagram",
    description=(
        "Train the K = 3 learners (sarsa1, sarsa2, sarsa3, proposed, proposed2) and the "
        "references on every cell of the grid σ² x n (task.sigma2 x task.flip_every) in one "
        "compiled call; write depth.json and depth.png into --out."
    ),
    config=default_config,
    prepare=prepare,
    run=run,
    fixed={"task.sigma2": _AXIS, "task.flip_every": _AXIS, "checkpoint.trials": _FOLLOWS},
    cluster=True,
    greedy=True,
    report=report,
    finished=finished,
    examples=(
        "jaxattn reproduce depth --sets 4 --trials 2000 --out results/depth_quick",
        "jaxattn reproduce depth --set learner.epsilon=0.05 --out results/depth_eps",
    ),
)
