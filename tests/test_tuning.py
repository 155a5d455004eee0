"""``jaxattn reproduce tuning`` at a toy size: tuning.json's keys and numbers, the held-out
evaluation on sets disjoint from the tuning sets, and its retraining equal to a separate run."""

import json
import math

import jax
import numpy as np
import pytest

from jaxattn.app import cli
from jaxattn.app import config as C
from jaxattn.app.cli import main
from jaxattn.app.runs import train_capture
from jaxattn.core.draws import set_keys
from jaxattn.experiments import tuning

SETS, TRIALS = 3, 40


@pytest.fixture(scope="module")
def record(tmp_path_factory):
    out = tmp_path_factory.mktemp("tuning") / "run"
    argv = ["reproduce", "tuning", "--no-progress", "--sets", str(SETS), "--trials", str(TRIALS)]
    assert main(argv + ["--out", str(out)]) == 0
    assert (out / "tuning.png").stat().st_size > 10_000
    return json.loads((out / "tuning.json").read_text())


def test_tuning_json_has_every_key(record):
    assert record["sets"] == SETS and record["trials"] == TRIALS and record["window"] == 4
    assert record["grid"] == {"alpha": list(tuning.ALPHAS), "epsilon": list(tuning.EPSILONS)}
    assert set(record["tasks"]) == set(tuning.TASKS)
    for name, t in record["tasks"].items():
        k = tuning.TASKS[name][0]
        learners = ["sarsa1", "sarsa2", "proposed"] if k == 2 else [
            "sarsa1", "sarsa2", "sarsa3", "proposed", "proposed2"]  # fmt: skip
        assert t["learners"] == learners
        assert len(t["grid"]) == 24
        for row in t["grid"]:
            assert set(row["final_success"]) == set(learners) == set(row["se"])
            assert all(0 <= v <= 1 for v in row["final_success"].values())
        for n in learners:
            ch = t["chosen"][n]
            best = max(r["final_success"][n] for r in t["grid"])
            assert ch["final_success"] == best
            first = next(r for r in t["grid"] if r["final_success"][n] == best)
            assert (ch["alpha"], ch["epsilon"]) == (first["alpha"], first["epsilon"])
            assert 1 <= ch["paper_point"]["rank"] <= 24
            held = t["held_out"][n]
            assert (held["alpha"], held["epsilon"]) == (ch["alpha"], ch["epsilon"])
            assert 0 <= held["final_success"] <= 1 and held["se"] >= 0
        labels = ["proposed - best tuned single", "proposed - sarsa2"]
        labels += ["proposed - proposed2"] if k == 3 else []
        assert list(t["differences"]) == labels
        best = t["best_single"]
        assert best == max((n for n in learners if n.startswith("sarsa")),
                           key=lambda n: t["chosen"][n]["final_success"])  # fmt: skip
        d = t["differences"]["proposed - sarsa2"]
        want = t["held_out"]["proposed"]["final_success"] - t["held_out"]["sarsa2"]["final_success"]
        assert d["value"] == pytest.approx(want, abs=1e-12) and d["se"] >= 0
        assert set(t["references"]) == {"reference1", "reference2"}


def test_the_held_out_sets_are_disjoint_from_the_tuning_sets(record):
    assert record["seeds"]["tuning"] != record["seeds"]["evaluation"]
    cfg = tuning.default_config(SETS, TRIALS)
    (s_t, ids_t), (s_e, ids_e) = tuning.sets_of(cfg, "tuning"), tuning.sets_of(cfg, "evaluation")
    assert (s_t, s_e) == (tuning.TUNING_SEED, tuning.EVAL_SEED) and s_t != s_e
    assert record["set_ids"] == {"tuning": ids_t, "evaluation": ids_e}
    keys_t = np.asarray(jax.random.key_data(set_keys(s_t, ids_t)))
    keys_e = np.asarray(jax.random.key_data(set_keys(s_e, ids_e)))
    assert not {tuple(k) for k in keys_t} & {tuple(k) for k in keys_e}


def test_the_held_out_numbers_are_a_separate_run_on_the_evaluation_sets(record):
    """proposed's held-out success at capture σ² = 0.0225 equals a run of that point alone on
    the evaluation seed, and differs from the same point on the tuning seed."""
    task = "capture sigma2=0.0225"
    held = record["tasks"][task]["held_out"]["proposed"]
    cfg = tuning.point_config(
        tuning.task_config(tuning.default_config(SETS, TRIALS), task), held["alpha"],
        held["epsilon"],
    )  # fmt: skip
    runs = {}
    for seed in (tuning.EVAL_SEED, tuning.TUNING_SEED):
        result = train_capture(C.set_field(cfg, "run.seed", seed), snapshot_trials=())
        per_set = tuning.per_set_final(result.success_of("proposed")[0])
        runs[seed] = per_set
    x = runs[tuning.EVAL_SEED]
    assert held["final_success"] == float(x.mean())
    assert held["se"] == pytest.approx(float(x.std(ddof=1) / math.sqrt(SETS)), abs=0)
    assert runs[tuning.TUNING_SEED].tobytes() != x.tobytes()


def test_the_cli_states_the_default_size(capsys):
    from jaxattn.core import defaults as D

    assert (D.TUNING_SETS, D.TUNING_TRIALS) == (tuning.SETS, tuning.TRIALS)
    with pytest.raises(SystemExit):
        cli._parser().parse_args(["reproduce", "tuning", "--help"])
    shown = capsys.readouterr().out
    assert f"(default {tuning.SETS})" in shown and f"(default {tuning.TRIALS})" in shown
    cfg = tuning.default_config()
    assert (cfg.run.sets, cfg.run.trials, cfg.run.seed) == (tuning.SETS, tuning.TRIALS, 0)
