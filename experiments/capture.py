"""``jaxattn reproduce capture``: Fig. 3 (success curves) and Fig. 4 (dominance maps) of the
paper, optionally swept over any traced field or a grid of them.

The run is :func:`jaxattn.app.batch.run`: every set x learner (``sarsa1``, ``sarsa2``,
``proposed``; with ``learner.layers=3`` also ``sarsa3`` and ``proposed2``) x sweep value and the
two reference policies in one compiled call, resumable. Besides the common files
(``config.json``, ``metrics.json``, snapshots ``checkpoints/trial_<t>/``, the train state,
``summary.json``; ``sweep.png`` for a sweep), each folder holds ``fig3.png``, and from the
snapshots ``dominance.json``, ``fig4.png`` and ``policy.png`` (:mod:`.qtables`).
"""

from __future__ import annotations

from pathlib import Path

from jaxattn.app import config as C
from jaxattn.app.experiment import Experiment

QTABLES = "jaxattn.experiments.qtables"


def title(cfg: C.CaptureExperiment, swept: bool = False) -> str:
    """The curves' title: σ² (and the flip period n of a swept folder)."""
    return f"σ² = {cfg.task.sigma2:g}" + (f", n = {cfg.task.flip_every}" if swept else "")


def fig3(success, names, path: Path, cfg: C.CaptureExperiment, swept: bool = False) -> Path:
    """``fig3.png`` of one config, as the experiment draws it (the notebook uses it too)."""
    from jaxattn.app.batch import curves
    from jaxattn.figures.labels import learner_labels

    return curves(success, names, path, title(cfg, swept), learner_labels(cfg.learner.layers))


def build(cfg: C.CaptureExperiment, cfgs):
    """The batch of a config's sweep (:func:`jaxattn.app.runs.build_configs`)."""
    from jaxattn.app.runs import build_configs

    return build_configs(cfg, cfgs)


def outputs():
    from jaxattn.app.batch import Outputs
    from jaxattn.figures.labels import CAPTURE_LAYERS

    return Outputs(
        curves="fig3.png", window=2000,  # the paper's Fig. 3 left: a 2000-trial average
        title=title, per_folder=(f"{QTABLES}:write_dominance", f"{QTABLES}:write_policy"),
        modules=(QTABLES,), layer_names=CAPTURE_LAYERS,
    )  # fmt: skip


def prepare(cfg: C.CaptureExperiment) -> C.CaptureExperiment:
    return C.validate(C.resolve(cfg))


def run(cfg: C.CaptureExperiment, out: Path, sweep=None, progress: bool = True,
        force: bool = False, resume: bool = False, greedy: int = 0) -> dict:  # fmt: skip
    """Train (or continue an interrupted run), then write the files. Returns {folder: metrics}.

    ``sweep``: ``(field, values)``, or a list of them for a grid (their Cartesian product,
    :func:`jaxattn.app.runs.sweep_configs`), all trained in one compiled call."""
    from jaxattn.app import batch

    return batch.run(EXPERIMENT, cfg, out, build, outputs(), sweep=sweep, progress=progress,
                     force=force, resume=resume, greedy=greedy)  # fmt: skip


def identity(cfg: C.CaptureExperiment, sweep) -> dict:
    """What a resumed run must match (``config.json``): :meth:`Experiment.identity`."""
    return EXPERIMENT.identity(cfg, sweep)


EXPERIMENT = Experiment(
    name="capture",
    order=1,  # in `jaxattn reproduce all`
    summary="Fig. 3 (and Fig. 4) of the paper",
    description=(
        "Train sarsa1, sarsa2 and proposed (and run the two references) on the capture task; "
        "write metrics.json, fig3.png, fig4.png, dominance.json, policy.png and Q-table "
        "snapshots into --out, and print final success ± SE."
    ),
    config=C.CaptureExperiment,
    prepare=prepare,
    run=run,
    sweep_example="task.sigma2=0.15,0.0225",
    sweepable=frozenset(C.SWEEPABLE),
    resumable=True,
    cluster=True,
    greedy=True,
    set_example="--set task.sigma2=0.0225 --set learner.alpha=0.08,0",
    examples=(
        "jaxattn reproduce capture --sets 8 --trials 2000 --out results/quick",
        "jaxattn reproduce capture --sweep task.sigma2=0.15,0.0225 --out results/sigma2",
        "jaxattn reproduce capture --set learner.epsilon=0.05 --set learner.alpha=0.08,0 "
        "--out results/eps",
        "jaxattn reproduce capture --sweep 'learner.alpha=0.08;0.04' --sets 20 --out results/alpha",
        "jaxattn reproduce capture --resume results/sigma2     "
        "# continue (or finish) an interrupted run",
    ),
    in_all={"sweep": ("task.sigma2", [0.15, 0.0225])},
)
