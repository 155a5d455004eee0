"""``jaxattn reproduce tuning``: does the proposed learner's advantage survive tuning each learner?

Every learner gets its own learning rate α (every layer together) and exploration rate ε from
the grid ALPHAS x EPSILONS, on three tasks (TASKS): the capture task at σ² = 0.0225 and at the
paper's σ² = 0.15 (K = 2: ``sarsa1``, ``sarsa2``, ``proposed``), and the depth task at n = 2,
σ² = 0.01 (K = 3: also ``sarsa3`` and ``proposed2``). The protocol (docs/results/tuning.md):

  * **selection**: every grid point trains every learner on the *tuning sets* (``run.seed`` =
    :data:`TUNING_SEED`, set ids ``0 .. S-1``); a learner's chosen point is the one of highest
    final success (mean over sets of the last ceil(T / 10) trials), the first in grid order
    (smaller α, then smaller ε) on a tie;
  * **evaluation**: each learner is retrained at its chosen point on the *evaluation sets*
    (``run.seed`` = :data:`EVAL_SEED`, set ids ``0 .. S-1``: every draw is keyed by
    ``fold_in(key(seed), set_id)``, so no evaluation set is a tuning set) and its held-out
    final success ± SE is reported;
  * **paired differences** on the evaluation sets (every learner of a set met the same agents):
    proposed − the best tuned single layer (the single-layer learner of highest *tuning*
    final success at its chosen point), proposed − sarsa2, and for K = 3 proposed − proposed2;
    each is the mean over sets of the per-set difference, ± the SE of those differences.

The two capture tasks train in one compiled call (their 2 x 24 points are its sweep axis W), the
depth task in another; the evaluation is one call per K as well (W: the distinct chosen points).
Writes ``tuning.json`` (:func:`run`'s record) and ``tuning.png``
(:func:`jaxattn.figures.plots.tuning_maps`).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
from tqdm import tqdm

from jaxattn.app import config as C
from jaxattn.app.experiment import Experiment
from jaxattn.core import defaults as D
from jaxattn.files.outputs import read_json, versions, write_json
from jaxattn.files.resume import prepare_output
from jaxattn.trainer import distributed

ALPHAS = (0.01, 0.02, 0.04, 0.08, 0.16, 0.32)  # every layer together
EPSILONS = (0.02, 0.05, 0.1, 0.2)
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


def grid() -> list[tuple[float, float]]:
    """The grid's points, α outermost."""
    return [(a, e) for a in ALPHAS for e in EPSILONS]


def sets_of(cfg: C.CaptureExperiment, phase: str) -> tuple[int, list[int]]:
    """``(seed, set ids)`` of the ``"tuning"`` or ``"evaluation"`` sets of ``cfg``'s size."""
    seed = {"tuning": TUNING_SEED, "evaluation": EVAL_SEED}[phase]
    return seed, list(range(cfg.run.sets))


def identity(cfg: C.CaptureExperiment) -> dict:
    return {
        "task": "tuning",
        "config": C.to_dict(cfg),
        "grid": {"alpha": list(ALPHAS), "epsilon": list(EPSILONS)},
        "tasks": {k: list(v) for k, v in TASKS.items()},
        "seeds": {"tuning": TUNING_SEED, "evaluation": EVAL_SEED},
    }


def _se(x: np.ndarray) -> float:
    return float(x.std(ddof=1) / math.sqrt(x.size)) if x.size > 1 else float("nan")


def per_set_final(success: np.ndarray) -> np.ndarray:
    """Each set's final success, float64 [..., sets, runs], from success [..., sets, runs, T]:
    its mean over the last ceil(T / 10) trials (``final_success`` of
    :func:`jaxattn.core.analysis.success_metrics`, before the mean over sets)."""
    last = max(1, math.ceil(success.shape[-1] / 10))
    return success[..., -last:].sum(axis=-1, dtype=np.float64) / last


def _train(cfgs, seed: int, set_ids, desc: str, progress: bool):
    """One compiled call over ``cfgs`` (the sweep axis) on the sets ``(seed, set_ids)``."""
    from jaxattn.app.runs import train_configs

    base = C.set_field(cfgs[0], "run.seed", seed)
    cfgs = [C.set_field(c, "run.seed", seed) for c in cfgs]
    with tqdm(total=base.run.trials, desc=desc, unit="trial", disable=not progress) as bar:
        result = train_configs(
            base, cfgs, set_ids=set_ids, snapshot_trials=(),
            on_chunk=lambda p: bar.update(p.trial - bar.n),
        )  # fmt: skip
    return result


def _groups() -> dict[int, list[str]]:
    """The tasks by K (one compiled call each)."""
    out: dict[int, list[str]] = {}
    for task, (layers, _, _) in TASKS.items():
        out.setdefault(layers, []).append(task)
    return out


def _grid_record(per_set: np.ndarray, names, learners) -> list[dict]:
    """Every grid point of one task, from per-set finals [points, sets, runs]."""
    rows = []
    for (a, e), ps in zip(grid(), per_set, strict=True):
        rows.append({
            "alpha": a, "epsilon": e,
            "final_success": {n: float(ps[:, names.index(n)].mean()) for n in learners},
            "se": {n: _se(ps[:, names.index(n)]) for n in learners},
        })  # fmt: skip
    return rows


def choose(rows: list[dict], name: str) -> dict:
    """Learner ``name``'s chosen point of a task's grid rows: the highest final success, the
    first in grid order on a tie; with its rank of the paper's point (1 = best)."""
    scores = [r["final_success"][name] for r in rows]
    best = int(np.argmax(scores))  # the first maximum
    paper = next(
        i for i, r in enumerate(rows)
        if (r["alpha"], r["epsilon"]) == (PAPER_POINT["alpha"], PAPER_POINT["epsilon"])
    )  # fmt: skip
    return {
        "alpha": rows[best]["alpha"], "epsilon": rows[best]["epsilon"],
        "final_success": scores[best], "se": rows[best]["se"][name],
        "paper_point": {"final_success": scores[paper], "se": rows[paper]["se"][name],
                        "rank": 1 + sum(s > scores[paper] for s in scores)},
    }  # fmt: skip


def _tune(cfg, group: list[str], progress: bool, timing: dict) -> dict:
    """The tuning phase of the tasks of one K: their grid rows and chosen points."""
    cfgs = [point_config(task_config(cfg, t), a, e) for t in group for a, e in grid()]
    seed, ids = sets_of(cfg, "tuning")
    k = cfgs[0].learner.layers
    result = _train(cfgs, seed, ids, f"tuning K={k} ({len(cfgs)} points)", progress)
    _add_timing(timing, result, _steps(cfg))
    names = list(result.run_names)
    learners = [n for n in names if not n.startswith("reference")]
    per_set = per_set_final(result.success).reshape(len(group), len(grid()), len(ids), -1)
    out = {}
    for t, ps in zip(group, per_set, strict=True):
        rows = _grid_record(ps, names, learners)
        layers, sigma2, flip_every = TASKS[t]
        out[t] = {"layers": layers, "sigma2": sigma2, "flip_every": flip_every,
                  "learners": learners, "grid": rows,
                  "chosen": {n: choose(rows, n) for n in learners}}  # fmt: skip
    return out


def _evaluate(cfg, group: list[str], tuned: dict, progress: bool, timing: dict) -> None:
    """The evaluation phase of one K: each learner retrained at its chosen point on the
    evaluation sets; adds ``held_out``, ``best_single``, ``differences`` and ``references``."""
    points = []  # (task, alpha, epsilon), distinct
    for t in group:
        for ch in tuned[t]["chosen"].values():
            if (t, ch["alpha"], ch["epsilon"]) not in points:
                points.append((t, ch["alpha"], ch["epsilon"]))
    cfgs = [point_config(task_config(cfg, t), a, e) for t, a, e in points]
    seed, ids = sets_of(cfg, "evaluation")
    k = cfgs[0].learner.layers
    result = _train(cfgs, seed, ids, f"evaluation K={k} ({len(cfgs)} points)", progress)
    _add_timing(timing, result, _steps(cfg))
    names = list(result.run_names)
    per_set = per_set_final(result.success)  # [points, sets, runs]
    for t in group:
        rec = tuned[t]
        col = {}
        for n, ch in rec["chosen"].items():
            w = points.index((t, ch["alpha"], ch["epsilon"]))
            col[n] = per_set[w, :, names.index(n)]
        rec["held_out"] = {
            n: {"alpha": rec["chosen"][n]["alpha"], "epsilon": rec["chosen"][n]["epsilon"],
                "final_success": float(x.mean()), "se": _se(x)}
            for n, x in col.items()
        }  # fmt: skip
        w0 = next(i for i, p in enumerate(points) if p[0] == t)
        rec["references"] = {
            n: {"final_success": float(per_set[w0, :, names.index(n)].mean()),
                "se": _se(per_set[w0, :, names.index(n)])}
            for n in names if n.startswith("reference")
        }  # fmt: skip
        _differences(rec, col)


def _differences(rec: dict, col: dict[str, np.ndarray]) -> None:
    singles = [n for n in SINGLES if n in col]
    best = max(singles, key=lambda n: rec["chosen"][n]["final_success"])  # by tuning sets
    rec["best_single"] = best
    pairs = [("proposed - best tuned single", "proposed", best),
             ("proposed - sarsa2", "proposed", "sarsa2")]  # fmt: skip
    if "proposed2" in col:
        pairs.append(("proposed - proposed2", "proposed", "proposed2"))
    rec["differences"] = {}
    for label, a, b in pairs:
        d = col[a] - col[b]
        rec["differences"][label] = {"value": float(d.mean()), "se": _se(d), "a": a, "b": b}


def _steps(cfg: C.CaptureExperiment) -> int:
    """Decisions a trial: the start gap over the gap closed a step (docs/spec.md §2)."""
    return round(cfg.task.start_gap / (cfg.task.speed * cfg.task.dt))


def _add_timing(timing: dict, result, steps: int) -> None:
    """Add one train call's compile and train time and learner steps (``steps`` a trial)."""
    timing["compile_s"] = timing.get("compile_s", 0.0) + result.compile_s
    timing["run_s"] = timing.get("run_s", 0.0) + result.run_s
    timing["device"] = result.device
    timing["chunk_backend"] = result.chunk_backend
    runs = result.success.shape[0] * result.success.shape[1] * result.success.shape[2]
    total = runs * result.success.shape[3] * steps
    timing["learner_steps"] = timing.get("learner_steps", 0) + total


def run(cfg: C.CaptureExperiment, out: Path, progress: bool = True, force: bool = False) -> dict:
    """Tune, evaluate and write ``tuning.json`` and ``tuning.png``; returns the record.
    ``cfg`` gives the size (``run.sets``, ``run.trials``) and every field the grid leaves
    alone; its ``run.seed`` is replaced by the tuning and evaluation seeds. (No resumable train
    state: the default size takes minutes.)"""
    from jaxattn.figures import plots

    cfg = C.validate(C.resolve(cfg))
    out = Path(out)
    ident = identity(cfg)
    prepare_output(out, ident, force=force, resume=False)
    timing: dict = {}
    tasks: dict = {}
    for group in _groups().values():
        tuned = _tune(cfg, group, progress, timing)
        _evaluate(cfg, group, tuned, progress, timing)
        tasks.update(tuned)
    record = {
        "sets": cfg.run.sets,
        "trials": cfg.run.trials,
        "window": max(1, math.ceil(cfg.run.trials / 10)),
        "grid": ident["grid"],
        "paper_point": PAPER_POINT,
        "seeds": ident["seeds"],
        "set_ids": {p: sets_of(cfg, p)[1] for p in ("tuning", "evaluation")},
        "config": C.to_dict(cfg),
        "identity": ident,
        "tasks": tasks,
        "timing": timing,
        "versions": versions(),
    }

    def write():  # process 0 alone; the others wait for it, and fail if it fails
        write_json(out / "tuning.json", record)
        plots.tuning_maps(record, out / "tuning.png")

    distributed.on_primary(write)
    return record


def finished(out: Path, cfg: C.CaptureExperiment) -> bool:
    """``out/tuning.json`` holds a finished run of this config and protocol."""
    data = read_json(Path(out) / "tuning.json")
    if not isinstance(data, dict):
        return False
    return data.get("identity") == json.loads(json.dumps(identity(C.resolve(cfg))))


def summary_lines(record: dict) -> list[str]:
    """The CLI's table: per task, each learner's chosen point and held-out final success, then
    the paired differences."""
    lines = [
        f"held-out final success (mean over {record['sets']} evaluation sets of the last "
        f"{record['window']} of {record['trials']} trials, ± SE), each learner at its tuned α, ε:"
    ]
    for task, t in record["tasks"].items():
        lines.append(f"  {task}")
        for n, h in t["held_out"].items():
            lines.append(
                f"    {n:<10} α={h['alpha']:<5g} ε={h['epsilon']:<5g} "
                f"{h['final_success']:.3f} ± {h['se']:.3f}"
            )
        for label, d in t["differences"].items():
            lines.append(f"    {label}: {d['value']:+.3f} ± {d['se']:.3f}")
    return lines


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
    summary="does the proposed learner's advantage survive tuning α and ε per learner?",
    description=(
        "Tune α (every layer) x ε per learner on tuning sets, at σ² = 0.0225 and 0.15 and on "
        "the depth task (n = 2, σ² = 0.01); retrain each learner at its chosen point on "
        "disjoint evaluation sets; write tuning.json and tuning.png into --out and print the "
        "held-out final success ± SE and the paired differences."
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
