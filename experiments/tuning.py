"""``jaxattn reproduce tuning``: does the proposed learner's advantage survive tuning each learner?

Every learner gets its own learning rate α (every layer together) and exploration rate ε from a
grid that brackets its optimum, on three tasks (TASKS): the capture task at σ² = 0.0225 and at
the paper's σ² = 0.15 (K = 2: ``sarsa1``, ``sarsa2``, ``proposed``), and the depth task at
n = 2, σ² = 0.01 (K = 3: also ``sarsa3`` and ``proposed2``). The protocol
(docs/results/tuning.md):

  * **two measures** of a trained learner: *on-policy* success, its mean over the last
    ceil(T / 10) training trials (the exploring policy, as the paper's curves), and *greedy*
    success, its mean over as many evaluation trials played with ε = 0 and learning off
    (:func:`jaxattn.trainer.evaluate.evaluate`: trials of their own, the same for every learner
    of a set);
  * **selection** on the *tuning sets* (``run.seed`` = :data:`TUNING_SEED`): every grid point
    trains every learner, and each learner has two chosen points, the one of highest on-policy
    and the one of highest greedy success (the first in grid order, α then ε, on a tie);
  * **the bracketing rule** (:func:`extend`): an axis of a task's grid on which some learner's
    chosen point (by either measure) sits at the grid's end, short of the axis' natural bound,
    gains the next value of its ladder (:func:`beyond`) there, and the new points are trained;
    repeated until every chosen point is inside its grid or at a bound (at most
    :data:`MAX_ROUNDS` rounds). A learner of k layers is trained only where k·α <= 1 (one TD
    update moves its total value by k·α·δ; beyond 1 it overshoots the target);
  * **evaluation**: each learner is retrained at both its chosen points on the *evaluation
    sets* (``run.seed`` = :data:`EVAL_SEED`; every draw is keyed by ``fold_in(key(seed),
    set_id)``, so no evaluation set is a tuning set) and both measures are held-out numbers;
  * **paired differences** on the evaluation sets, for each choice and measure: proposed −
    the best tuned single layer (the single-layer learner of highest *tuning*-set success under
    that choice), proposed − sarsa2, and for K = 3 proposed − proposed2.

A round trains its new points of one K in as few compiled calls as the memory limit allows
(:func:`jaxattn.app.runs.memory_limit`), each followed by the greedy evaluation of its tables.
Writes ``tuning.json`` (:func:`run`'s record) and ``tuning.png`` (:func:`figure`).
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from jaxattn.app import config as C
from jaxattn.app.experiment import Experiment
from jaxattn.core import defaults as D
from jaxattn.core.analysis import final_window, mean_se, paired_difference, per_set_final
from jaxattn.files import run_folder
from jaxattn.files.outputs import read_json, versions
from jaxattn.files.resume import output_folder, write_record
from jaxattn.trainer.options import FAST_CPU_COMPILE, CompileOptions

# The trainer, its evaluation and the learners import JAX: imported where used, so that the
# command line reads this module's EXPERIMENT without importing JAX.

# The grid of the protocol as first fixed (2026-12-20); the rule extends it.
PROTOCOL_GRID = {"alpha": (0.01, 0.02, 0.04, 0.08, 0.16, 0.32), "epsilon": (0.02, 0.05, 0.1, 0.2)}
# Each task's grid at the start of a run: the protocol's grid extended by the rule on a pilot
# of 10 tuning sets x 20,000 trials (2026-12-22; docs/results/tuning.md); a run extends it
# further wherever the rule asks.
START_GRID = {
    "capture sigma2=0.0225": {"alpha": (0.01, 0.02, 0.04, 0.08, 0.16, 0.32, 0.64, 1.0),
                              "epsilon": (0.0, 0.01, 0.02, 0.05, 0.1, 0.2, 0.4)},
    "capture sigma2=0.15": {"alpha": (0.005, 0.01, 0.02, 0.04, 0.08, 0.16, 0.32),
                            "epsilon": (0.0, 0.01, 0.02, 0.05, 0.1, 0.2, 0.4, 0.8, 1.0)},
    "depth n=2 sigma2=0.01": {"alpha": (0.01, 0.02, 0.04, 0.08, 0.16, 0.32, 0.64),
                              "epsilon": (0.0, 0.01, 0.02, 0.05, 0.1, 0.2, 0.4)},
}  # fmt: skip
MAX_ROUNDS = 6
MEASURES = ("on_policy", "greedy")
PAPER_POINT = {"alpha": 0.08, "epsilon": 0.1}  # the paper's α, the project's ε (docs/spec.md §1)
# name -> (layers K, task.sigma2, task.flip_every)
TASKS = {
    "capture sigma2=0.0225": (2, 0.0225, 1),
    "capture sigma2=0.15": (2, 0.15, 1),
    "depth n=2 sigma2=0.01": (3, 0.01, 2),
}
SINGLES = ("sarsa1", "sarsa2", "sarsa3")
TUNING_SEED = 0
EVAL_SEED = 1
# The evaluation's extra copies of a call's tables, for the memory split: its input as played,
# its padded device layout, the device copy and the host copy it returns.
EVAL_COPIES = 4
FAST = CompileOptions(cpu_compiler_options=FAST_CPU_COMPILE)  # the capture task's (no number moves)
# Default size (chosen by measurement to fit about 15 minutes on the 2-core CPU;
# docs/results/tuning.md).
SETS = D.TUNING_SETS
TRIALS = D.TUNING_TRIALS


def default_config(sets: int = SETS, trials: int = TRIALS) -> C.CaptureExperiment:
    """The tuning experiment's base config (the capture defaults at this size, tuning seed)."""
    cfg = C.CaptureExperiment(
        run=C.RunConfig(sets=sets, trials=trials, seed=TUNING_SEED),
        checkpoint=C.CheckpointConfig(trials=(trials,)),
    )
    return C.resolve(cfg)


def task_config(cfg: C.CaptureExperiment, task: str) -> C.CaptureExperiment:
    """``cfg`` set to one task of :data:`TASKS` (its K, σ² and n)."""
    layers, sigma2, flip_every = TASKS[task]
    lc = cfg.learner
    cfg = C.set_field(cfg, "learner", C.LearnerConfig(
        alpha=(lc.alpha[0],) * layers, lam=(lc.lam[0],) * layers, bias=lc.bias,
        epsilon=lc.epsilon, gamma=lc.gamma, layers=layers,
    ))  # fmt: skip
    cfg = C.set_field(C.set_field(cfg, "task.sigma2", sigma2), "task.flip_every", flip_every)
    return C.validate(C.resolve(cfg))


def point_config(cfg: C.CaptureExperiment, alpha: float, epsilon: float) -> C.CaptureExperiment:
    """``cfg`` at one grid point: α on every layer, ε."""
    cfg = C.set_field(cfg, "learner.alpha", (alpha,) * cfg.learner.layers)
    return C.set_field(cfg, "learner.epsilon", epsilon)


def sets_of(cfg: C.CaptureExperiment, phase: str) -> tuple[int, list[int]]:
    """``(seed, set ids)`` of the ``"tuning"`` or ``"evaluation"`` sets of ``cfg``'s size."""
    seed = {"tuning": TUNING_SEED, "evaluation": EVAL_SEED}[phase]
    return seed, list(range(cfg.run.sets))


def eval_trials(cfg: C.CaptureExperiment) -> int:
    """Greedy evaluation trials per set: as many as the on-policy measure's final window."""
    return final_window(cfg.run.trials)


# -- the bracketing rule ----------------------------------------------------------------------

RULE = {
    "alpha": "below: halve; above: double, capped at the natural bound 1",
    "epsilon": "below: halve while >= 0.01, then the natural bound 0; above: double, capped at 1",
    "learner bound": "a learner of k layers is trained where k * alpha <= 1",
    "extend": "an axis end where some learner's chosen point (by either measure) sits, short of "
    "its bound, gains the next value; repeated until none does",
}


def beyond(axis: str, value: float, side: str) -> float | None:
    """The rule's next value of ``axis`` (``"alpha"`` or ``"epsilon"``) past ``value`` on
    ``side`` (``"low"`` or ``"high"``); None past a natural bound (ε = 0, α = 1, ε = 1)."""
    if side == "high":
        return None if value >= 1.0 else min(2.0 * value, 1.0)
    if axis == "alpha":
        return value / 2.0
    if value <= 0.0:
        return None
    return value / 2.0 if value / 2.0 >= 0.01 else 0.0


def active_layers(name: str, layers: int) -> int:
    """The layers learner ``name`` learns in (its TD update moves its total value by that many
    times α·δ)."""
    from jaxattn.core.learners import layer_mask

    return int(sum(layer_mask(name, layers)))


def trainable(name: str, layers: int, alpha: float) -> bool:
    """The rule's learner bound: k·α <= 1 for a learner of k layers."""
    return active_layers(name, layers) * alpha <= 1.0 + 1e-9


def position(grid: dict, name: str, layers: int, alpha: float, epsilon: float) -> dict:
    """Where a chosen point sits on each axis of ``grid``: ``interior``, ``bound`` (at a
    natural bound, or the learner's own: the next α would exceed it) or ``low edge`` /
    ``high edge`` (the rule extends the grid there)."""
    alphas = sorted(grid["alpha"])
    mine = [a for a in alphas if trainable(name, layers, a)]
    if alpha == alphas[0] and len(alphas) > 1:
        a_pos = "low edge"
    elif alpha == mine[-1]:
        nxt = beyond("alpha", alpha, "high")
        a_pos = "bound" if nxt is None or not trainable(name, layers, nxt) else "high edge"
    else:
        a_pos = "interior"
    eps = sorted(grid["epsilon"])
    if epsilon in (eps[0], eps[-1]):
        side = "low" if epsilon == eps[0] else "high"
        e_pos = "bound" if beyond("epsilon", epsilon, side) is None else f"{side} edge"
    else:
        e_pos = "interior"
    return {"alpha": a_pos, "epsilon": e_pos}


def extend(grid: dict, positions) -> dict:
    """``grid`` after one round of the rule, given the chosen points' ``positions``
    (:func:`position`); the same grid where every one is interior or at a bound."""
    out = {axis: sorted(grid[axis]) for axis in ("alpha", "epsilon")}
    for axis in ("alpha", "epsilon"):
        for side, end in (("low", 0), ("high", -1)):
            if any(p[axis] == f"{side} edge" for p in positions):
                nxt = beyond(axis, out[axis][end], side)
                if nxt is not None and nxt not in out[axis]:
                    out[axis] = sorted(out[axis] + [nxt])
    return out


def grid_points(grid: dict) -> list[tuple[float, float]]:
    """A grid's points, α outermost (grid order)."""
    return [(a, e) for a in sorted(grid["alpha"]) for e in sorted(grid["epsilon"])]


def identity(cfg: C.CaptureExperiment) -> dict:
    from jaxattn.trainer.evaluate import EVAL_TRIAL0

    return {
        "task": "tuning",
        "config": C.to_dict(cfg),
        "start_grid": {t: {k: list(v) for k, v in g.items()} for t, g in START_GRID.items()},
        "rule": RULE,
        "max_rounds": MAX_ROUNDS,
        "tasks": {k: list(v) for k, v in TASKS.items()},
        "seeds": {"tuning": TUNING_SEED, "evaluation": EVAL_SEED},
        "eval_trials": eval_trials(cfg),
        "eval_trial0": EVAL_TRIAL0,
    }


# -- training and greedy evaluation of grid points ----------------------------------------------


def _per_call(batch, sets: int, trials: int, chunk: int) -> int:
    """The most grid points one call of ``batch``'s shape holds under the memory limit: its
    training (:func:`jaxattn.app.runs.estimate_memory`) and the greedy evaluation's copies of
    its tables."""
    from jaxattn.app import runs as R

    limit, _ = R.memory_limit()
    n = len(batch.names)

    def need(points: int) -> int:
        est = R.estimate_memory(
            batch.layers, points=points, sets=sets, learners=n,
            runs=n + len(batch.task.references), trials=trials, chunk=min(chunk, trials),
            steps=batch.task.max_steps, snapshots=0,
        )  # fmt: skip
        return est["total"] + EVAL_COPIES * est["tables"] // 2

    points = _points(batch)
    while points > 1 and need(points) > limit:
        points -= 1
    return points


def _points(batch) -> int:
    return int(np.shape(batch.lparams.epsilon)[0])


def _take(batch, idx):
    """The sweep values ``idx`` of ``batch``."""
    import jax

    pick = lambda x: np.asarray(x)[idx]  # noqa: E731
    return batch._replace(tparams=jax.tree.map(pick, batch.tparams),
                          lparams=jax.tree.map(pick, batch.lparams))  # fmt: skip


def _bar(total: int, desc: str, progress: bool):
    bar = tqdm(total=total, desc=desc, unit="trial", disable=not progress, leave=False)
    return bar, (lambda p: bar.update(p.trial - bar.n))


def train_points(cfg, points, phase: str, progress: bool = False, timing: dict | None = None):
    """Train every learner at ``points`` [(task, α, ε)], all of one K, on the ``phase`` sets,
    and play each one's final tables greedily (``references`` too on the evaluation sets).

    Returns ``(names, {point: {"on_policy": [S, R], "greedy": [S, R]}})``: per-set on-policy
    success (the last window of training) and greedy success (every evaluation trial), float64,
    R the learners then the references (``greedy`` of a reference only on the evaluation sets);
    NaN where a learner is beyond its bound (:func:`trainable`; it trains with α = 0 there)."""
    from jaxattn.app import runs as R
    from jaxattn.trainer.evaluate import evaluate

    seed, ids = sets_of(cfg, phase)
    cfgs = [C.set_field(point_config(task_config(cfg, t), a, e), "run.seed", seed)
            for t, a, e in points]  # fmt: skip
    batch = R.build_configs(cfgs[0], cfgs)
    k = cfgs[0].learner.layers
    names = batch.names
    off = np.array([[not trainable(n, k, a) for n in names] for _, a, _ in points])
    alpha = np.where(off[:, :, None], 0.0, batch.lparams.alpha).astype(np.float32)
    batch = batch._replace(lparams=batch.lparams._replace(alpha=alpha))
    trials, n_eval, refs = cfg.run.trials, eval_trials(cfg), phase == "evaluation"
    per = _per_call(batch, len(ids), trials, cfg.run.chunk)
    calls = np.array_split(np.arange(len(points)), math.ceil(len(points) / per))
    out = {}
    for i, idx in enumerate(calls):
        sub = _take(batch, idx)
        what = f"{phase} K={k}: {len(idx)} points" + (f", call {i + 1}/{len(calls)}"
                                                      if len(calls) > 1 else "")  # fmt: skip
        bar, on_chunk = _bar(trials, what, progress)
        with bar:
            result = R.train_batch(sub, sets=len(ids), trials=trials, seed=seed, set_ids=ids,
                                   chunk=cfg.run.chunk, backend=cfg.run.backend,
                                   on_chunk=on_chunk, options=FAST)  # fmt: skip
        on = per_set_final(result.success)  # [W, S, R]
        bar, on_chunk = _bar(n_eval, f"greedy, {what}", progress)
        with bar:
            ev = evaluate(sub.task, sub.layers, sub.tparams, result.tables, sub.lparams,
                          sub.names, sets=len(ids), set_ids=ids, seed=seed, trials=n_eval,
                          references=refs, chunk=cfg.run.chunk, backend=cfg.run.backend,
                          options=FAST, on_chunk=on_chunk)  # fmt: skip
        greedy = np.stack([ev.per_set(n) for n in ev.run_names], -1)  # [W, S, R or L]
        if not refs:
            pad = np.full(greedy.shape[:2] + (on.shape[-1] - greedy.shape[-1],), np.nan)
            greedy = np.concatenate([greedy, pad], -1)
        _count(timing, result, ev, cfg)
        del result, ev
        for local, w in enumerate(idx):
            mask = np.concatenate([off[w], np.zeros(on.shape[-1] - len(names), bool)])[None]
            out[points[w]] = {"on_policy": np.where(mask, np.nan, on[local]),
                              "greedy": np.where(mask, np.nan, greedy[local])}  # fmt: skip
    return tuple(names) + tuple(batch.task.references), out


def _count(timing: dict | None, result, ev, cfg) -> None:
    """Add one training and its greedy evaluation: compile and run times, learner steps
    (references included) and ``calls``, two a training (its own and its evaluation's)."""
    if timing is None:
        return
    steps = round(cfg.task.start_gap / (cfg.task.speed * cfg.task.dt))  # decisions a trial
    for r in (result, ev):
        timing["compile_s"] = timing.get("compile_s", 0.0) + r.compile_s
        timing["run_s"] = timing.get("run_s", 0.0) + r.run_s
    timing["learner_steps"] = timing.get("learner_steps", 0) + int(
        result.success.size * steps + ev.success.size * steps
    )
    timing["calls"] = timing.get("calls", 0) + 2
    timing["device"], timing["chunk_backend"] = result.device, result.chunk_backend


def _groups(tasks) -> dict[int, list[str]]:
    """The tasks by K (one compiled call, or a few, each)."""
    out: dict[int, list[str]] = {}
    for task in tasks:
        out.setdefault(TASKS[task][0], []).append(task)
    return out


def _ms(x) -> dict | None:
    """``{"mean", "se"}`` over sets of per-set values (None if NaN: beyond the bound)."""
    x = np.asarray(x, np.float64)
    if np.isnan(x).any():
        return None
    m, se = mean_se(x)
    return {"mean": m, "se": None if math.isnan(se) else se}


def choose(rows: list[dict], name: str, measure: str) -> int:
    """The index of learner ``name``'s chosen point among a task's grid ``rows`` (grid order)
    by ``measure``'s tuning-set mean: the highest, the first on a tie."""
    scores = [r[measure][name]["mean"] if r[measure][name] else -np.inf for r in rows]
    return int(np.argmax(scores))  # the first maximum


def _chosen(t: dict, rows: list[dict]) -> dict:
    """Each learner's chosen point by each measure, with where it sits and the paper point's
    rank (1 = best of the points the learner trained at)."""
    k = t["layers"]
    out = {}
    for m in MEASURES:
        out[m] = {}
        for n in t["learners"]:
            best = rows[choose(rows, n, m)]
            scores = [r[m][n]["mean"] for r in rows if r[m][n]]
            paper = next(r for r in rows if (r["alpha"], r["epsilon"]) ==
                         (PAPER_POINT["alpha"], PAPER_POINT["epsilon"]))  # fmt: skip
            out[m][n] = {
                "alpha": best["alpha"], "epsilon": best["epsilon"],
                **{x: best[x][n] for x in MEASURES},
                "position": position(t["grid"], n, k, best["alpha"], best["epsilon"]),
                "paper_point": {"rank": 1 + sum(s > paper[m][n]["mean"] for s in scores),
                                "of": len(scores), **{x: paper[x][n] for x in MEASURES}},
            }  # fmt: skip
    return out


def tune(cfg, progress: bool = False, timing: dict | None = None) -> dict:
    """The tuning phase: every task's grid from :data:`START_GRID`, extended by the rule until
    every chosen point is interior or at a bound; per task its rows, chosen points and rounds.
    Reads the tuning sets only."""
    grids = {t: {a: sorted(v) for a, v in START_GRID[t].items()} for t in TASKS}
    scores: dict = {t: {} for t in TASKS}  # task -> (α, ε) -> per-set measures [S, R]
    rounds = {t: [] for t in TASKS}
    names: dict = {}
    tasks: dict = {}
    for _ in range(MAX_ROUNDS):
        for t in TASKS:
            if not rounds[t] or rounds[t][-1] != grids[t]:
                rounds[t].append({k: list(v) for k, v in grids[t].items()})
        for group in _groups(TASKS).values():
            points = [(t, a, e) for t in group for a, e in grid_points(grids[t])
                      if (a, e) not in scores[t]]  # fmt: skip
            if points:
                got_names, got = train_points(cfg, points, "tuning", progress, timing)
                for t in group:
                    names[t] = got_names
                for (t, a, e), v in got.items():
                    scores[t][(a, e)] = v
        changed = False
        for t in TASKS:
            tasks[t] = _task_record(t, grids[t], names[t], scores[t], rounds[t])
            positions = [ch["position"] for m in MEASURES for ch in tasks[t]["chosen"][m].values()]
            new = extend(grids[t], positions)
            changed |= new != grids[t]
            grids[t] = new
        if not changed:
            break
    return tasks


def _task_record(task, grid, names, scores, rounds) -> dict:
    layers, sigma2, flip_every = TASKS[task]
    learners = [n for n in names if not n.startswith("reference")]
    rows = []
    for a, e in grid_points(grid):
        s = scores[(a, e)]
        rows.append({"alpha": a, "epsilon": e, **{
            m: {n: _ms(s[m][:, names.index(n)]) for n in learners} for m in MEASURES}})  # fmt: skip
    t = {"layers": layers, "sigma2": sigma2, "flip_every": flip_every, "learners": learners,
         "grid": {k: list(v) for k, v in grid.items()}, "rounds": list(rounds),
         "alpha_bound": {n: 1.0 / active_layers(n, layers) for n in learners},
         "points": rows}  # fmt: skip
    t["chosen"] = _chosen(t, rows)
    t["bracketed"] = all(
        v in ("interior", "bound")
        for m in MEASURES for ch in t["chosen"][m].values() for v in ch["position"].values()
    )  # fmt: skip
    return t


def held_out(cfg, tasks: dict, progress: bool = False, timing: dict | None = None) -> None:
    """The evaluation phase: each learner retrained at both its chosen points on the evaluation
    sets; adds ``held_out``, ``references``, ``best_single`` and ``differences`` to each task."""
    for group in _groups(tasks).values():
        points = []
        for t in group:
            for m in MEASURES:
                for ch in tasks[t]["chosen"][m].values():
                    if (t, ch["alpha"], ch["epsilon"]) not in points:
                        points.append((t, ch["alpha"], ch["epsilon"]))
        names, got = train_points(cfg, points, "evaluation", progress, timing)
        for t in group:
            rec = tasks[t]
            col = {m: {} for m in MEASURES}  # choice -> learner -> measure -> per set [S]
            rec["held_out"] = {}
            for c in MEASURES:
                rec["held_out"][c] = {}
                for n, ch in rec["chosen"][c].items():
                    s = got[(t, ch["alpha"], ch["epsilon"])]
                    col[c][n] = {m: s[m][:, names.index(n)] for m in MEASURES}
                    measured = {m: _ms(col[c][n][m]) for m in MEASURES}
                    rec["held_out"][c][n] = {"alpha": ch["alpha"], "epsilon": ch["epsilon"],
                                             **measured}  # fmt: skip
            first = got[next(p for p in points if p[0] == t)]
            rec["references"] = {
                n: {m: _ms(first[m][:, names.index(n)]) for m in MEASURES}
                for n in names if n.startswith("reference")
            }  # fmt: skip
            _differences(rec, col)


def _differences(rec: dict, col: dict) -> None:
    """``best_single`` and ``differences[choice][measure][label]`` of one task."""
    rec["best_single"], rec["differences"] = {}, {}
    for c in MEASURES:
        singles = [n for n in SINGLES if n in col[c]]
        best = max(singles, key=lambda n: rec["chosen"][c][n][c]["mean"])  # by tuning sets
        rec["best_single"][c] = best
        pairs = [("proposed - best tuned single", "proposed", best),
                 ("proposed - sarsa2", "proposed", "sarsa2")]  # fmt: skip
        if "proposed2" in col[c]:
            pairs.append(("proposed - proposed2", "proposed", "proposed2"))
        rec["differences"][c] = {
            m: {label: dict(paired_difference(col[c][a][m], col[c][b][m]), a=a, b=b)
                for label, a, b in pairs}
            for m in MEASURES
        }  # fmt: skip


def run(cfg: C.CaptureExperiment, out: Path, progress: bool = True, force: bool = False) -> dict:
    """Tune (extending the grids by the rule), evaluate and write ``tuning.json`` and
    ``tuning.png``; returns the record. ``cfg`` gives the size (``run.sets``, ``run.trials``)
    and every field the grid leaves alone; its ``run.seed`` is replaced by the tuning and
    evaluation seeds. (No resumable train state: the default size takes minutes.)"""
    from jaxattn.trainer.evaluate import EVAL_TRIAL0

    cfg = C.validate(C.resolve(cfg))
    out = Path(out)
    ident = identity(cfg)
    with output_folder(out, ident, force=force):
        timing: dict = {}
        t0 = time.perf_counter()
        tasks = tune(cfg, progress, timing)
        held_out(cfg, tasks, progress, timing)
        timing["wall_s"] = time.perf_counter() - t0
        record = {
            "sets": cfg.run.sets,
            "trials": cfg.run.trials,
            "window": final_window(cfg.run.trials),
            "eval_trials": eval_trials(cfg),
            "eval_trial0": EVAL_TRIAL0,
            "measures": list(MEASURES),
            "protocol_grid": {k: list(v) for k, v in PROTOCOL_GRID.items()},
            "start_grid": ident["start_grid"],
            "rule": RULE,
            "paper_point": PAPER_POINT,
            "seeds": ident["seeds"],
            "set_ids": {p: sets_of(cfg, p)[1] for p in ("tuning", "evaluation")},
            "config": C.to_dict(cfg),
            "identity": ident,
            "tasks": tasks,
            "timing": timing,
            "versions": versions(),
        }

        write_record(out, "tuning.json", record, lambda r: figure(r, out / "tuning.png"))
    return record


def finished(out: Path, cfg: C.CaptureExperiment) -> bool:
    """``out/tuning.json`` holds a finished run of this config and protocol, every file as
    sealed."""
    data = read_json(Path(out) / "tuning.json")
    if not isinstance(data, dict):
        return False
    same = data.get("identity") == json.loads(json.dumps(identity(C.resolve(cfg))))
    return same and run_folder.damage(out) is None


# -- what it prints and draws -------------------------------------------------------------------

LABEL = {"on_policy": "on-policy", "greedy": "greedy"}


def _pm(x: dict | None) -> str:
    if x is None:
        return "—"
    return f"{x['mean']:.3f} ± {x['se']:.3f}" if x["se"] is not None else f"{x['mean']:.3f}"


def summary_lines(record: dict) -> list[str]:
    """The CLI's table: per task and choice, each learner's chosen point and both held-out
    measures, then the paired differences in both measures, the best tuned single named."""
    lines = [
        f"held-out success on {record['sets']} evaluation sets (± SE): on-policy = the last "
        f"{record['window']} of {record['trials']} training trials; greedy = "
        f"{record['eval_trials']} evaluation trials, ε = 0, learning off"
    ]
    for task, t in record["tasks"].items():
        g = t["grid"]
        lines.append(
            f"  {task}: grid α {min(g['alpha']):g}..{max(g['alpha']):g} ({len(g['alpha'])}) × "
            f"ε {min(g['epsilon']):g}..{max(g['epsilon']):g} ({len(g['epsilon'])})"
            + ("" if t["bracketed"] else "; NOT bracketed (see tuning.json)")
        )
        for c in MEASURES:
            lines.append(f"    chosen by {LABEL[c]} tuning success:{'on-policy':>17}{'greedy':>16}")
            for n, h in t["held_out"][c].items():
                lines.append(f"      {n:<10} α={h['alpha']:<6g} ε={h['epsilon']:<6g}"
                             f"{_pm(h['on_policy']):>16}{_pm(h['greedy']):>16}")  # fmt: skip
            for label, d in t["differences"][c]["on_policy"].items():
                what = label.replace(" - ", " − ")
                if label == "proposed - best tuned single":
                    what += f" ({t['best_single'][c]})"
                dg = t["differences"][c]["greedy"][label]
                lines.append(f"      {what}: on-policy {d['value']:+.3f} ± {d['se']:.3f}, "
                             f"greedy {dg['value']:+.3f} ± {dg['se']:.3f}")  # fmt: skip
    return lines


def figure(record: dict, path) -> Path:
    """``tuning.png``: per task, tuning-set success over α (rows) × ε (columns) per learner,
    on-policy above and greedy below, each row's chosen point framed in red, the paper's point
    dashed white, the held-out number at the chosen point in the panel's title. The two capture
    tasks share the top row, the depth task fills the bottom one."""
    import matplotlib.pyplot as plt

    from jaxattn.figures.plots import _success_map, save

    tasks = record["tasks"]
    rows = list(_groups(tasks).values())
    # a task's width: its panels, each as wide as its ε columns ask, and its colour bar
    widths = {t: len(tasks[t]["learners"]) * (0.33 * len(tasks[t]["grid"]["epsilon"]) + 0.55)
              + 0.9 for t in tasks}  # fmt: skip
    width = max(sum(widths[t] for t in r) for r in rows)
    fig = plt.figure(figsize=(width, 5.6 * len(rows) + 0.5), layout="constrained")
    subrows = fig.subfigures(len(rows), 1, squeeze=False)[:, 0]
    pp = record["paper_point"]
    for sub_row, row in zip(subrows, rows, strict=True):
        ratios = [widths[t] for t in row]
        subs = sub_row.subfigures(1, len(row), width_ratios=ratios, squeeze=False)[0]
        for sub, task in zip(subs, row, strict=True):
            t = tasks[task]
            alphas, eps = sorted(t["grid"]["alpha"]), sorted(t["grid"]["epsilon"])
            v = {m: {n: np.full((len(alphas), len(eps)), np.nan) for n in t["learners"]}
                 for m in MEASURES}  # fmt: skip
            for p in t["points"]:
                i, j = alphas.index(p["alpha"]), eps.index(p["epsilon"])
                for m in MEASURES:
                    for n in t["learners"]:
                        if p[m][n] is not None:
                            v[m][n][i, j] = p[m][n]["mean"]
            every = [x for m in MEASURES for x in v[m].values()]
            vmin = float(np.nanmin([np.nanmin(x) for x in every]))
            vmax = max(vmin + 1e-3, float(np.nanmax([np.nanmax(x) for x in every])))
            axes = sub.subplots(2, len(t["learners"]), squeeze=False)
            for r, m in enumerate(MEASURES):
                for c, n in enumerate(t["learners"]):
                    ax = axes[r, c]
                    ch = t["chosen"][m][n]
                    mark = (alphas.index(ch["alpha"]), eps.index(ch["epsilon"]))
                    paper = (alphas.index(pp["alpha"]), eps.index(pp["epsilon"]))
                    labels = [f"{e:g}" for e in eps], [f"{a:g}" for a in alphas]
                    im = _success_map(ax, v[m][n], None, *labels, vmin, vmax, mark, paper)
                    held = t["held_out"][m][n]
                    ax.set_title(f"{n}, {LABEL[m]}\nheld out {_pm(held[m])}", fontsize=8.5)
                    ax.set_xlabel("ε", fontsize=8)
                    if len(eps) > 7:
                        ax.tick_params(axis="x", labelrotation=90)
                    ax.set_ylabel("α (every layer)" if c == 0 else "", fontsize=8)
            sub.colorbar(im, ax=axes.ravel().tolist(), location="right", shrink=0.7,
                         label="tuning-set success")  # fmt: skip
            sub.suptitle(task.replace("sigma2", "σ²"), fontsize=10)
    fig.suptitle(
        f"Tuning: success over α × ε on {record['sets']} tuning sets × {record['trials']:,} "
        f"trials. Each task: on-policy above (the last {record['window']:,} training trials), "
        f"greedy below ({record['eval_trials']:,} trials, ε = 0, learning off)\nred frame: the "
        f"chosen point by that measure; dashed white: α = {pp['alpha']:g}, ε = {pp['epsilon']:g};"
        " blank: beyond the learner's bound k·α ≤ 1",
        fontsize=10,
    )
    return save(fig, path)


def _prepare(cfg: C.CaptureExperiment) -> C.CaptureExperiment:
    """Resolve and check a tuning config (its snapshot at the last trial follows run.trials)."""
    cfg = C.resolve(cfg)
    if isinstance(cfg.run.trials, int):
        cfg = C.set_field(cfg, "checkpoint.trials", (cfg.run.trials,))
    return C.validate(cfg)


def _run(cfg, out, sweep=None, progress: bool = True, force: bool = False, resume=False):
    return run(cfg, out, progress=progress, force=force)


_SET_BY_THE_PROTOCOL = "set by the tuning protocol (not settable)"
EXPERIMENT = Experiment(
    name="tuning",
    order=3,  # in `jaxattn reproduce all`
    summary="does the proposed learner's advantage survive tuning α and ε per learner?",
    description=(
        "Tune α (every layer) x ε per learner on tuning sets, at σ² = 0.0225 and 0.15 and on "
        "the depth task (n = 2, σ² = 0.01), on a grid extended until it brackets every "
        "learner's choice; measure on-policy and greedy success; retrain each learner at its "
        "chosen points on disjoint evaluation sets; write tuning.json and tuning.png into --out "
        "and print both held-out measures ± SE and the paired differences."
    ),
    config=default_config,
    prepare=_prepare,
    run=_run,
    fixed={
        name: _SET_BY_THE_PROTOCOL
        for name in (
            "learner.alpha",
            "learner.epsilon",
            "learner.layers",
            "task.sigma2",
            "task.flip_every",
            "run.seed",
            "checkpoint.trials",
        )
    },  # fmt: skip
    report=lambda out, record: summary_lines(record),
    finished=finished,
    set_example="--set learner.bias=0.01",
    examples=("jaxattn reproduce tuning --sets 4 --trials 2000 --out results/tuning_quick",),
)
