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

import jax
import numpy as np
from tqdm import tqdm

from jaxattn.app import config as C
from jaxattn.core import learners as L
from jaxattn.core.analysis import moving_average
from jaxattn.files.outputs import versions, write_json
from jaxattn.files.resume import prepare_output
from jaxattn.tasks import classic_control as CC
from jaxattn.trainer.train import stack_learners, train

LEARNERS = ("sarsa1", "sarsa2", "proposed")
PAIRS = (("proposed", "sarsa1"), ("proposed", "sarsa2"), ("sarsa2", "sarsa1"))
FINAL_FRACTION = 0.1  # final values: the mean over the last 10 % of episodes
THRESHOLD_FRACTION = 0.5  # episodes to reach half the best learner's final success


def window(episodes: int) -> int:
    """Moving-average window of the curves: 5 % of the episodes, at least 1."""
    return max(1, episodes // 20)


def build(name: str, lc: C.LearnerConfig):
    """``(task, layers, task params [1], learner params [1, L])`` of one environment."""
    task, tparams = CC.make(name)
    layers = L.Layers(task.mesh, task.layer_dims, task.n_actions)
    learners = L.presets(2, lc.alpha, lc.lam, lc.epsilon, lc.gamma, lc.bias)
    lparams = jax.tree.map(lambda x: x[None], stack_learners({k: learners[k] for k in LEARNERS}))
    return task, layers, jax.tree.map(lambda x: x[None], tparams), lparams


def _mean_se(x: np.ndarray) -> tuple[float, float]:
    """Mean and standard error over the first axis (sets)."""
    n = x.shape[0]
    return float(x.mean()), float(x.std(ddof=1) / np.sqrt(n)) if n > 1 else 0.0


def summarize(success: np.ndarray, returns: np.ndarray, names, episodes: int) -> dict:
    """Curves and final numbers of one environment. ``success`` bool and ``returns`` float
    [sets, learners, episodes]."""
    w = window(episodes)
    tail = max(1, int(round(episodes * FINAL_FRACTION)))
    succ, ret = success.astype(np.float64), returns.astype(np.float64)
    ma_s, ma_r = moving_average(succ, w), moving_average(ret, w)  # [sets, learners, episodes]
    final_s, final_r = succ[..., -tail:].mean(-1), ret[..., -tail:].mean(-1)  # [sets, learners]
    sets = succ.shape[0]
    se = (lambda x: x.std(0, ddof=1) / np.sqrt(sets)) if sets > 1 else np.zeros_like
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
            "final_success": _mean_se(final_s[:, i]),
            "final_return": _mean_se(final_r[:, i]),
            "mean_success": _mean_se(succ[:, i].mean(-1)),
            "episodes_to_threshold": int(reached[0]) + 1 if reached.size else None,
        }
    for a, b in PAIRS:
        ia, ib = names.index(a), names.index(b)
        out["paired"][f"{a} - {b}"] = {
            "final_success": _mean_se(final_s[:, ia] - final_s[:, ib]),
            "final_return": _mean_se(final_r[:, ia] - final_r[:, ib]),
            "mean_success": _mean_se(succ[:, ia].mean(-1) - succ[:, ib].mean(-1)),
        }
    out["threshold"] = {
        "success": threshold,
        "rule": f"{THRESHOLD_FRACTION:g} x the best learner's final success; the first episode "
        f"at which a learner's set-mean {w}-episode moving average reaches it",
    }
    return out


def run(
    cfg: C.GeneralizeExperiment,
    out: Path,
    progress: bool = True,
    force: bool = False,
    envs: tuple[str, ...] | None = None,
) -> dict:
    """Train every environment (one compiled call each), then write the files."""
    from jaxattn.figures import plots

    cfg = C.validate_generalize(cfg)
    out = Path(out)
    prepare_output(out, {}, force=force, resume=False)
    envs = tuple(envs or CC.ENVIRONMENTS)
    r = cfg.run
    record = {"config": C.to_dict(cfg), "sets": r.sets, "episodes": r.episodes}
    record["environments"], timing = {}, {}
    t_all = time.perf_counter()
    for name in envs:
        spec = CC.ENVIRONMENTS[name]
        task, layers, tparams, lparams = build(name, cfg.learner)
        t0 = time.perf_counter()
        with tqdm(total=r.episodes, desc=name, unit="episode", disable=not progress) as bar:
            result = train(
                task, layers, tparams, lparams, LEARNERS, sets=r.sets, trials=r.episodes,
                seed=r.seed, chunk=r.chunk, record_returns=True,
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
    record["versions"] = dict(versions(), gymnax=_gymnax_version())
    write_json(out / "generalize.json", record)
    plots.generalize_curves(record, out / "generalize.png")
    return record


def _gymnax_version() -> str:
    from importlib.metadata import version

    return version("gymnax")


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
