"""``jaxattn reproduce generalize``: the competitive learner on gymnax's classic-control tasks.

The paper (§V.B) says attention depth "might be applicable to any RL that has a number of
choices for state space". MountainCar, CartPole and Acrobot have the paper's split: positions
are shallow, velocities deep (:mod:`jaxattn.tasks.classic_control`). For each environment,
``sarsa1`` (positions), ``sarsa2`` (positions and velocities) and ``proposed`` (both layers,
eqs. 4-5) train with the capture task's learner parameters (paper, and our gamma = 1 and
epsilon = 0.1), every set and learner of an environment in one compiled chunk function of the
same trainer.

Writes ``DIR/generalize.json`` (per environment and learner: success and return curves, final
values and paired differences with their standard errors across sets, episodes to a threshold)
and ``DIR/generalize.png``.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from jaxattn.app import config as C
from jaxattn.app.experiment import EPISODES, SETS, Experiment
from jaxattn.core.analysis import final_window, mean_se, moving_average
from jaxattn.files.outputs import versions
from jaxattn.files.resume import output_folder, write_record

LEARNERS = ("sarsa1", "sarsa2", "proposed")
LAYER_NAMES = ("positions", "positions, velocities")
PAIRS = (("proposed", "sarsa1"), ("proposed", "sarsa2"), ("sarsa2", "sarsa1"))
THRESHOLD_FRACTION = 0.5  # episodes to reach half the best learner's final success


def window(episodes: int) -> int:
    """Moving-average window of the curves: 5 % of the episodes, at least 1."""
    return max(1, episodes // 20)


def build(name: str, cfg: C.GeneralizeExperiment):
    """The :class:`~jaxattn.app.runs.Batch` of one environment (one sweep value)."""
    from jaxattn.app.runs import build_batch, learner_params
    from jaxattn.tasks import classic_control as CC

    task, tparams = CC.make(name)

    def learners(c, n_layers):
        presets = learner_params(c.learner, n_layers)
        return {k: presets[k] for k in LEARNERS}

    return build_batch(task, [cfg], lambda c: tparams, learners)


def summarize(success: np.ndarray, returns: np.ndarray, names, episodes: int) -> dict:
    """Curves and final numbers of one environment. ``success`` bool and ``returns`` float
    [sets, learners, episodes]."""
    w = window(episodes)
    tail = final_window(episodes)
    succ, ret = success.astype(np.float64), returns.astype(np.float64)
    ma_s, ma_r = moving_average(succ, w), moving_average(ret, w)  # [sets, learners, episodes]
    final_s, final_r = succ[..., -tail:].mean(-1), ret[..., -tail:].mean(-1)  # [sets, learners]
    se = lambda x: mean_se(x)[1]  # noqa: E731
    out = {"window": w, "final_episodes": tail, "learners": {}, "paired": {}}
    best = float(final_s.mean(0).max())
    threshold = THRESHOLD_FRACTION * best
    for i, name in enumerate(names):
        curve = ma_s[:, i].mean(0)
        reached = np.nonzero(curve >= threshold)[0] if best > 0 else np.array([], int)
        out["learners"][name] = {
            "success_curve": curve.tolist(),
            "success_curve_se": se(ma_s[:, i]).tolist(),
            "return_curve": ma_r[:, i].mean(0).tolist(),
            "return_curve_se": se(ma_r[:, i]).tolist(),
            "final_success": mean_se(final_s[:, i]),
            "final_return": mean_se(final_r[:, i]),
            "mean_success": mean_se(succ[:, i].mean(-1)),
            "episodes_to_threshold": int(reached[0]) + 1 if reached.size else None,
        }
    for a, b in PAIRS:
        ia, ib = names.index(a), names.index(b)
        out["paired"][f"{a} - {b}"] = {
            "final_success": mean_se(final_s[:, ia] - final_s[:, ib]),
            "final_return": mean_se(final_r[:, ia] - final_r[:, ib]),
            "mean_success": mean_se(succ[:, ia].mean(-1) - succ[:, ib].mean(-1)),
        }
    out["threshold"] = {
        "success": threshold,
        "rule": f"{THRESHOLD_FRACTION:g} x the best learner's final success; the first episode "
        f"at which a learner's set-mean {w}-episode moving average reaches it",
    }
    return out


def prepare(cfg: C.GeneralizeExperiment) -> C.GeneralizeExperiment:
    """Check every field of the generalisation experiment before anything compiles."""
    C.validate_learner(cfg.learner)
    C.check_fields(cfg.run, "run")
    return cfg


def run(
    cfg: C.GeneralizeExperiment,
    out: Path,
    progress: bool = True,
    force: bool = False,
    envs: tuple[str, ...] | None = None,
    sweep=None,
    resume: bool = False,
) -> dict:
    """Train every environment (one compiled call each), then write the files."""
    from jaxattn.app.runs import train_batch
    from jaxattn.tasks import classic_control as CC
    from jaxattn.trainer.options import DEFAULT

    cfg = prepare(cfg)
    out = Path(out)
    with output_folder(out, {}, force=force):
        envs = tuple(envs or CC.ENVIRONMENTS)
        r = cfg.run
        record = {"config": C.to_dict(cfg), "sets": r.sets, "episodes": r.episodes}
        record["environments"], timing = {}, {}
        t_all = time.perf_counter()
        for name in envs:
            spec = CC.ENVIRONMENTS[name]
            batch = build(name, cfg)
            task, lparams = batch.task, batch.lparams
            t0 = time.perf_counter()
            with tqdm(total=r.episodes, desc=name, unit="episode", disable=not progress) as bar:
                result = train_batch(
                    batch, sets=r.sets, trials=r.episodes, seed=r.seed, chunk=r.chunk,
                    record_returns=True, options=DEFAULT,  # -O2, as the numbers were made
                    backend="xla",  # gymnax steps are not elementwise (GymnaxTask's docstring)
                    on_chunk=lambda p, bar=bar: bar.update(p.trial - bar.n),
                )  # fmt: skip
            env_s = time.perf_counter() - t0
            summary = summarize(result.success[0], result.returns[0], list(LEARNERS), r.episodes)
            record["environments"][name] = {
                "gymnax_id": spec.gymnax_id,
                "success": spec.success_label,
                "layer1": list(spec.names[: spec.n_positions]),
                "layer2": list(spec.names),
                "mesh": {"low": list(task.mesh.low), "high": list(task.mesh.high),
                         "cells": list(task.mesh.cells)},
                "gamma": float(lparams.gamma[0, 0]),
                "max_steps": task.max_steps,
                **summary,
            }  # fmt: skip
            steps = r.sets * len(LEARNERS) * r.episodes * task.max_steps
            timing[name] = {
                "compile_s": result.compile_s,
                "run_s": result.run_s,
                "wall_s": env_s,
                # every run is stepped max_steps times an episode, ended or not
                "run_steps_per_s": steps / result.run_s if result.run_s > 0 else None,
                "backend": result.platform,  # the platform (key kept for old files)
                "device": result.device,
            }
        timing["total_s"] = time.perf_counter() - t_all
        record["timing"] = timing
        record["versions"] = versions()  # (gymnax's among them)
        write_record(out, "generalize.json", record,
                     lambda r: generalize_curves(r, out / "generalize.png"))  # fmt: skip
    return record


def summary_lines(record: dict) -> list[str]:
    """A short table of final success and return (mean ± SE over sets) per environment."""
    tail = None
    lines = []
    for name, env in record["environments"].items():
        tail = env["final_episodes"]
        for learner, d in env["learners"].items():
            (s, s_se), (r, r_se) = d["final_success"], d["final_return"]
            row = f"{name:12s} {learner:9s} success {s:.3f} ± {s_se:.3f}"
            lines.append(f"{row}   return {r:8.1f} ± {r_se:.1f}")
    return [f"final {tail} episodes, mean ± SE over {record['sets']} sets:"] + lines


def generalize_curves(record: dict, path) -> Path:
    """``generalize.png`` from ``generalize.json``: one column per environment, success (top) and
    return (bottom) against episodes, set-mean moving averages ± one standard error across
    sets."""
    import matplotlib.pyplot as plt

    from jaxattn.figures.labels import COLORS, learner_labels
    from jaxattn.figures.plots import save

    labels = learner_labels(2, LAYER_NAMES)
    envs = record["environments"]
    fig, axes = plt.subplots(
        2, len(envs), figsize=(5.0 * len(envs), 7.2), squeeze=False, layout="constrained"
    )
    for j, env in enumerate(envs.values()):
        for row, (key, ylabel) in enumerate((("success", "success rate"), ("return", "return"))):
            ax = axes[row][j]
            for learner, d in env["learners"].items():
                m = np.asarray(d[f"{key}_curve"])
                se = np.asarray(d[f"{key}_curve_se"])
                x = np.arange(1, len(m) + 1)
                color = COLORS.get(learner)
                ax.plot(x, m, color=color, lw=1.5, label=labels.get(learner, learner))
                ax.fill_between(x, m - se, m + se, color=color, alpha=0.25, lw=0)
            ax.set_xlim(1, record["episodes"])
            ax.grid(alpha=0.3)
            ax.set_xlabel("episode")
            ax.set_ylabel(ylabel)
            if row == 0:  # rare successes (CartPole) stay visible: the top follows the data
                top = max(max(d["success_curve"]) for d in env["learners"].values())
                ax.set_ylim(0, min(1.0, max(0.05, 1.15 * top)))
                ax.set_title(f"{env['gymnax_id']}: {env['success']}", fontsize=10)
    axes[0][0].legend(loc="upper left", fontsize=8)
    w = next(iter(envs.values()))["window"]
    fig.suptitle(
        f"attention depth beyond the capture task: {w}-episode moving averages, "
        f"mean ± SE over {record['sets']} sets",
        fontsize=11,
    )
    return save(fig, path)


EXPERIMENT = Experiment(
    name="generalize",
    order=5,  # in `jaxattn reproduce all`
    summary="sarsa1, sarsa2, proposed on gymnax's MountainCar, CartPole, Acrobot",
    description=(
        "Train sarsa1 (positions), sarsa2 (positions and velocities) and proposed (both layers) "
        "with the capture task's learner parameters on gymnax's MountainCar, CartPole and "
        "Acrobot, one compiled call each; write generalize.json and generalize.png into --out "
        "and print final success and return ± SE."
    ),
    config=C.GeneralizeExperiment,
    prepare=prepare,
    run=run,
    sizes=(SETS, EPISODES),
    report=lambda out, record: summary_lines(record),
    finished=lambda out, cfg: False,  # minutes, not hours: run again
    requires={"gymnax": "pip install -e '.[gymnax]'"},
    examples=("jaxattn reproduce generalize --sets 10 --episodes 500 --out results/gen_quick",),
)
