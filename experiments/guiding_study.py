"""The guiding task's open values: diagnosis runs and sweeps judged by learnability.

Learnability (the one criterion, fixed before any learner ranking was looked at): the best
single-layer learner's final success (``sarsa1`` or ``sarsa2``; last 10 % of the episodes, mean
over sets) as a fraction of the ``scripted`` reference's success over all episodes. New defaults
are chosen by it alone, never by which learner wins.

    python -m experiments.guiding_study diagnose OUT [--sets S] [--episodes E]
        [--eval-episodes M] [--set FIELD=VALUE ...] [--estimator-dir DIR]
    python -m experiments.guiding_study sweep OUT --sweep FIELD=V1,V2,... [--sets S]
        [--episodes E] [--set FIELD=VALUE ...] [--estimator-dir DIR]

``diagnose`` is ``jaxattn reproduce guiding`` plus ``diagnosis.json``
(:mod:`experiments.guiding_diagnosis`). ``sweep`` trains every value of a traced field
(``learner.*``, ``task.reward_*``) in one call of the trainer (a static one, such as
``task.time_limit`` or ``task.feature_bins``, in one call per value, sharing nothing) and writes
``sweep.json``: per value each run's final success, ``scripted``'s success, the learnability and
the paired differences between learners (mean ± SE across sets).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np

from jaxattn.app import config as C
from jaxattn.core.analysis import final_window, success_metrics
from jaxattn.files.outputs import versions, write_json
from jaxattn.trainer.train import train

from . import guiding
from .guiding_diagnosis import learnability, paired

TRACED_PREFIXES = ("learner.", "task.reward_")


def is_traced(name: str) -> bool:
    return name.startswith(TRACED_PREFIXES)


def parse_sweep(cfg: C.GuidingExperiment, text: str) -> tuple[str, list]:
    """``FIELD=V1,V2,...`` (``;`` between the values of a tuple field) -> (field, values)."""
    name, eq, rest = text.partition("=")
    name = name.strip()
    if not eq or not rest.strip():
        raise C.ConfigError("--sweep", text, "expected FIELD=V1,V2,...")
    sep = ";" if isinstance(C.get_field(cfg, name) if name in C.field_names(cfg) else 0,
                            tuple) else ","  # fmt: skip
    values = [C.parse_value(cfg, name, p) for p in rest.split(sep)]
    if len(set(map(repr, values))) != len(values):
        raise C.ConfigError(name, rest, "sweep values must be distinct")
    return name, values


def with_value(cfg: C.GuidingExperiment, name: str, value) -> C.GuidingExperiment:
    return guiding.prepare(C.set_field(cfg, name, value))


def value_summary(success: np.ndarray, names) -> dict:
    """Per sweep value: final success, scripted's, learnability, paired differences."""
    final = success_metrics(success, names, 10)["final_success"]
    last = final_window(success.shape[-1])
    learners = [n for n in names if n.startswith("sarsa") or n == "proposed"]
    pairs = {
        f"{a}-{b}": paired(success[:, names.index(a), -last:], success[:, names.index(b), -last:])
        for i, a in enumerate(learners)
        for b in learners[i + 1 :]
    }
    return {
        "final_success": final,
        "scripted_success": float(success[:, names.index("scripted")].mean()),
        "learnability": learnability(final, success, names),
        "paired_final_success": pairs,
    }


def train_values(cfg: C.GuidingExperiment, cfgs, estimator_dir: Path | None, table=None):
    """One trainer call for configs that differ only in traced fields: success bool
    [W, sets, runs, episodes], run names, the TrainResult. The estimator is ``cfg``'s (loaded
    from or saved to ``estimator_dir``), or ``table`` if given."""
    from jaxattn.app.runs import build_batch

    task = guiding.task_of(cfg)
    if table is None:
        table, _ = guiding.estimator_table(cfg, estimator_dir)
    batch = build_batch(
        task, cfgs, lambda c: task.params(table, guiding.env_params(c)), guiding.learners
    )
    result = train(*batch, sets=cfg.run.sets, trials=cfg.run.episodes, seed=cfg.run.seed,
                   chunk=cfg.run.chunk)  # fmt: skip
    return result.success, result.run_names, result


def sweep(cfg: C.GuidingExperiment, name: str, values, out: Path, estimator_dir=None) -> dict:
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    cfgs = [with_value(cfg, name, v) for v in values]
    record = {"field": name, "values": list(values), "traced": is_traced(name), "runs": []}
    t0 = time.perf_counter()
    if is_traced(name):
        success, names, result = train_values(cfg, cfgs, estimator_dir or out)
        timing = {"compile_s": result.compile_s, "run_s": result.run_s, "device": result.device}
        record["runs"] = [value_summary(success[w], names) for w in range(len(cfgs))]
        record["timing"] = [timing] * len(cfgs)
    else:
        record["timing"] = []
        for c in cfgs:
            success, names, result = train_values(c, [c], estimator_dir or out)
            record["runs"].append(value_summary(success[0], names))
            record["timing"].append(
                {"compile_s": result.compile_s, "run_s": result.run_s, "device": result.device}
            )
    record.update(
        names=list(names),
        sets=cfg.run.sets,
        episodes=cfg.run.episodes,
        total_s=time.perf_counter() - t0,
        config=C.to_dict(cfg),
        versions=versions(),
    )
    write_json(out / "sweep.json", record)
    return record


def _config(args) -> C.GuidingExperiment:
    cfg = C.apply_sets(C.GuidingExperiment(), args.set or [])
    run = dataclasses.replace(
        cfg.run,
        sets=args.sets if args.sets is not None else cfg.run.sets,
        episodes=args.episodes if args.episodes is not None else cfg.run.episodes,
    )
    return guiding.prepare(dataclasses.replace(cfg, run=run))


def main(argv=None) -> int:
    from jaxattn.app.cli import _use_all_cores

    _use_all_cores()  # as the CLI does: every core a device (the backend starts below)
    p = argparse.ArgumentParser(prog="python -m experiments.guiding_study")
    sub = p.add_subparsers(dest="command", required=True)
    for cmd in ("diagnose", "sweep"):
        s = sub.add_parser(cmd)
        s.add_argument("out", type=Path)
        s.add_argument("--sets", type=int)
        s.add_argument("--episodes", type=int)
        s.add_argument("--set", action="append", metavar="FIELD=VALUE")
        s.add_argument("--estimator-dir", type=Path)
        if cmd == "diagnose":
            s.add_argument("--eval-episodes", type=int, default=10)
        else:
            s.add_argument("--sweep", required=True, metavar="FIELD=V1,V2,...")
    args = p.parse_args(argv)
    try:
        cfg = _config(args)
        if args.command == "diagnose":
            guiding.run(cfg, args.out, force=True, estimator_dir=args.estimator_dir,
                        diagnose_episodes=args.eval_episodes)  # fmt: skip
            print(json.dumps(json.loads((args.out / "diagnosis.json").read_text())["learnability"]))
        else:
            name, values = parse_sweep(cfg, args.sweep)
            rec = sweep(cfg, name, values, args.out, args.estimator_dir)
            for v, r in zip(values, rec["runs"], strict=True):
                print(f"{name}={v}: learnability {r['learnability']}, final {r['final_success']}")
    except C.ConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
