"""``jaxattn reproduce tuning`` at a toy size: every key of tuning.json, the bracketing rule, the
held-out sets disjoint from the tuning sets, and the held-out numbers (both measures) equal to a
separate training and evaluation that leaves the tables as they were."""

import json

import jax
import numpy as np
import pytest

from jaxattn.app import cli
from jaxattn.app import config as C
from jaxattn.app.cli import main
from jaxattn.app.runs import build_configs, train_capture
from jaxattn.core.analysis import final_window, mean_se, per_set_final
from jaxattn.core.draws import set_keys
from jaxattn.experiments import tuning
from jaxattn.trainer.evaluate import EVAL_TRIAL0, evaluate_result

SETS, TRIALS = 3, 40
# A small start grid (the paper's point in it) and two rounds of the rule: the toy's ties put
# chosen points on the grid's edges, so the second round trains the points the rule adds.
SMALL = {"alpha": (0.04, 0.08, 0.16), "epsilon": (0.05, 0.1, 0.2)}


@pytest.fixture(scope="module")
def record(tmp_path_factory):
    out = tmp_path_factory.mktemp("tuning") / "run"
    argv = ["reproduce", "tuning", "--no-progress", "--sets", str(SETS), "--trials", str(TRIALS)]
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(tuning, "START_GRID", {t: SMALL for t in tuning.TASKS})
        mp.setattr(tuning, "MAX_ROUNDS", 2)
        assert main(argv + ["--out", str(out)]) == 0
    assert (out / "tuning.png").stat().st_size > 10_000
    return json.loads((out / "tuning.json").read_text())


TOP = {"sets", "trials", "window", "eval_trials", "eval_trial0", "measures", "protocol_grid",
       "start_grid", "rule", "paper_point", "seeds", "set_ids", "config", "identity", "tasks",
       "timing", "versions"}  # fmt: skip
TASK = {"layers", "sigma2", "flip_every", "learners", "grid", "rounds", "alpha_bound", "points",
        "chosen", "bracketed", "held_out", "references", "best_single", "differences"}  # fmt: skip
MEASURES = ["on_policy", "greedy"]


def _ms(x):
    assert set(x) == {"mean", "se"} and 0 <= x["mean"] <= 1 and x["se"] >= 0
    return x["mean"]


def test_tuning_json_has_every_key(record):
    assert set(record) == TOP
    assert record["sets"] == SETS and record["trials"] == TRIALS
    assert record["window"] == record["eval_trials"] == final_window(TRIALS) == 4
    assert record["eval_trial0"] == EVAL_TRIAL0 and record["measures"] == MEASURES
    assert record["protocol_grid"] == {k: list(v) for k, v in tuning.PROTOCOL_GRID.items()}
    assert record["rule"] == tuning.RULE and set(record["start_grid"]) == set(tuning.TASKS)
    assert {"compile_s", "run_s", "wall_s", "learner_steps", "calls"} <= set(record["timing"])
    assert set(record["tasks"]) == set(tuning.TASKS)
    for name, t in record["tasks"].items():
        k = tuning.TASKS[name][0]
        assert set(t) == TASK
        learners = ["sarsa1", "sarsa2", "proposed"] if k == 2 else [
            "sarsa1", "sarsa2", "sarsa3", "proposed", "proposed2"]  # fmt: skip
        assert t["learners"] == learners
        # the rounds: the start grid, then the rule's extensions (each a superset)
        assert t["rounds"][0] == {a: list(v) for a, v in SMALL.items()}
        assert 1 <= len(t["rounds"]) <= 2 and t["grid"] == t["rounds"][-1]
        for before, after in zip(t["rounds"], t["rounds"][1:], strict=False):
            assert all(set(before[a]) < set(after[a]) or before[a] == after[a] for a in before)
        points = [(r["alpha"], r["epsilon"]) for r in t["points"]]
        assert points == tuning.grid_points(t["grid"])
        for r in t["points"]:
            for m in MEASURES:
                assert set(r[m]) == set(learners)
                for n in learners:  # null where the learner is beyond its bound k·α <= 1
                    assert (r[m][n] is None) == (not tuning.trainable(n, k, r["alpha"]))
                    if r[m][n] is not None:
                        _ms(r[m][n])
        assert t["alpha_bound"] == {n: 1 / tuning.active_layers(n, k) for n in learners}
        for c in MEASURES:
            for n in learners:
                ch = t["chosen"][c][n]
                rows = [r for r in t["points"] if r[c][n] is not None]
                best = max(r[c][n]["mean"] for r in rows)
                first = next(r for r in rows if r[c][n]["mean"] == best)
                assert (ch["alpha"], ch["epsilon"]) == (first["alpha"], first["epsilon"])
                assert ch[c] == first[c][n] and ch["on_policy"] == first["on_policy"][n]
                assert ch["position"] == tuning.position(t["grid"], n, k, ch["alpha"],
                                                         ch["epsilon"])  # fmt: skip
                pp = ch["paper_point"]
                assert pp["of"] == len(rows) and 1 <= pp["rank"] <= pp["of"]
        positions = [ch["position"] for c in MEASURES for ch in t["chosen"][c].values()]
        inside = all(v in ("interior", "bound") for p in positions for v in p.values())
        assert t["bracketed"] == inside
        if len(t["rounds"]) == 2 and inside:  # the rule stopped: nothing more to add
            assert tuning.extend(t["grid"], positions) == t["grid"]


def test_tuning_json_holds_both_measures_held_out_and_their_differences(record):
    for name, t in record["tasks"].items():
        k, learners = tuning.TASKS[name][0], t["learners"]
        for c in MEASURES:
            for n in learners:
                ch, held = t["chosen"][c][n], t["held_out"][c][n]
                assert (held["alpha"], held["epsilon"]) == (ch["alpha"], ch["epsilon"])
                for m in MEASURES:
                    _ms(held[m])
        assert set(t["references"]) == {"reference1", "reference2"}
        for ref in t["references"].values():
            assert set(ref) == set(MEASURES) and all(_ms(ref[m]) >= 0 for m in MEASURES)
        labels = ["proposed - best tuned single", "proposed - sarsa2"]
        labels += ["proposed - proposed2"] if k == 3 else []
        for c in MEASURES:
            singles = [n for n in learners if n.startswith("sarsa")]
            best = max(singles, key=lambda n: t["chosen"][c][n][c]["mean"])
            assert t["best_single"][c] == best
            assert list(t["differences"][c]) == MEASURES
            for m in MEASURES:
                d = t["differences"][c][m]
                assert list(d) == labels
                assert (d["proposed - best tuned single"]["b"], d["proposed - sarsa2"]["b"]) == (
                    best, "sarsa2")  # fmt: skip
                held = t["held_out"][c]
                want = held["proposed"][m]["mean"] - held["sarsa2"][m]["mean"]
                assert d["proposed - sarsa2"]["value"] == pytest.approx(want, abs=1e-12)
                assert d["proposed - sarsa2"]["se"] >= 0


def test_the_bracketing_rule_by_hand():
    assert [tuning.beyond("epsilon", e, "low") for e in (0.04, 0.02, 0.01, 0.0)] == [
        0.02, 0.01, 0.0, None]  # fmt: skip
    assert [tuning.beyond("alpha", a, "high") for a in (0.32, 0.64, 1.0)] == [0.64, 1.0, None]
    assert tuning.beyond("alpha", 0.01, "low") == 0.005
    assert tuning.beyond("epsilon", 0.8, "high") == 1.0
    assert tuning.active_layers("proposed", 3) == 3 and tuning.active_layers("proposed2", 3) == 2
    assert tuning.trainable("sarsa3", 3, 1.0) and not tuning.trainable("proposed", 3, 0.64)
    grid = {"alpha": [0.08, 0.16, 0.32, 0.64], "epsilon": [0.0, 0.02, 0.05]}
    pos = tuning.position
    assert pos(grid, "sarsa1", 2, 0.16, 0.02) == {"alpha": "interior", "epsilon": "interior"}
    assert pos(grid, "sarsa1", 2, 0.64, 0.0) == {"alpha": "high edge", "epsilon": "bound"}
    # proposed (2 layers) trains up to α = 0.32; the next value, 0.64, is beyond its bound
    assert pos(grid, "proposed", 2, 0.32, 0.05) == {"alpha": "bound", "epsilon": "high edge"}
    assert pos(grid, "sarsa2", 2, 0.08, 0.02) == {"alpha": "low edge", "epsilon": "interior"}
    ext = tuning.extend(grid, [pos(grid, "sarsa1", 2, 0.64, 0.0), pos(grid, "sarsa2", 2, 0.08,
                                                                     0.05)])  # fmt: skip
    assert ext == {"alpha": [0.04, 0.08, 0.16, 0.32, 0.64, 1.0], "epsilon": [0.0, 0.02, 0.05, 0.1]}
    assert tuning.extend(grid, [pos(grid, "sarsa1", 2, 0.16, 0.02)]) == grid
    assert pos({"alpha": [0.5, 1.0], "epsilon": [0.5, 1.0]}, "sarsa1", 2, 1.0, 1.0) == {
        "alpha": "bound", "epsilon": "bound"}  # fmt: skip


def test_the_held_out_sets_are_disjoint_from_the_tuning_sets(record):
    assert record["seeds"]["tuning"] != record["seeds"]["evaluation"]
    cfg = tuning.default_config(SETS, TRIALS)
    (s_t, ids_t), (s_e, ids_e) = tuning.sets_of(cfg, "tuning"), tuning.sets_of(cfg, "evaluation")
    assert (s_t, s_e) == (tuning.TUNING_SEED, tuning.EVAL_SEED) and s_t != s_e
    assert record["set_ids"] == {"tuning": ids_t, "evaluation": ids_e}
    keys_t = np.asarray(jax.random.key_data(set_keys(s_t, ids_t)))
    keys_e = np.asarray(jax.random.key_data(set_keys(s_e, ids_e)))
    assert not {tuple(k) for k in keys_t} & {tuple(k) for k in keys_e}


def test_the_held_out_numbers_are_a_separate_training_and_evaluation(record):
    """proposed's held-out numbers at capture σ² = 0.0225 (its point chosen by greedy success)
    equal a training of that point alone on the evaluation seed and a separate greedy
    evaluation of its tables, which come back unchanged; on the tuning seed they differ."""
    task = "capture sigma2=0.0225"
    held = record["tasks"][task]["held_out"]["greedy"]["proposed"]
    cfg = tuning.point_config(tuning.task_config(tuning.default_config(SETS, TRIALS), task),
                              held["alpha"], held["epsilon"])  # fmt: skip
    runs = {}
    for seed in (tuning.EVAL_SEED, tuning.TUNING_SEED):
        c = C.set_field(cfg, "run.seed", seed)
        result = train_capture(c, snapshot_trials=())
        batch = build_configs(c, [c])
        before = tuple(t.copy() for t in result.tables)
        ev = evaluate_result(result, *batch[:4], trials=final_window(TRIALS), seed=seed,
                             learners=["proposed"])  # fmt: skip
        for a, b in zip(ev.tables, before, strict=True):  # the greedy play left them as they were
            assert a[:, :, 0].tobytes() == b[:, :, batch.names.index("proposed")].tobytes()
        runs[seed] = (per_set_final(result.success_of("proposed")[0]), ev.per_set("proposed")[0])
    on, greedy = runs[tuning.EVAL_SEED]
    assert (held["on_policy"]["mean"], held["on_policy"]["se"]) == mean_se(on)
    assert (held["greedy"]["mean"], held["greedy"]["se"]) == mean_se(greedy)
    assert runs[tuning.TUNING_SEED][0].tobytes() != on.tobytes()


def test_the_printout_names_the_best_tuned_single(record):
    lines = tuning.summary_lines(record)
    for t in record["tasks"].values():
        for c in MEASURES:
            best = t["best_single"][c]
            d = t["differences"][c]
            line = (f"proposed − best tuned single ({best}): on-policy "
                    f"{d['on_policy']['proposed - best tuned single']['value']:+.3f}")  # fmt: skip
            assert any(line in x for x in lines)
    # a single learner above proposed: the difference prints negative, the learner named
    fake = json.loads(json.dumps(record))
    t = fake["tasks"]["capture sigma2=0.15"]
    t["best_single"]["on_policy"] = "sarsa1"
    t["differences"]["on_policy"]["on_policy"]["proposed - best tuned single"]["value"] = -0.0123
    lines = tuning.summary_lines(fake)
    assert any("proposed − best tuned single (sarsa1): on-policy -0.012" in x for x in lines)


def test_the_cli_states_the_default_size(capsys):
    from jaxattn.core import defaults as D

    assert (D.TUNING_SETS, D.TUNING_TRIALS) == (tuning.SETS, tuning.TRIALS)
    with pytest.raises(SystemExit):
        cli._parser().parse_args(["reproduce", "tuning", "--help"])
    shown = capsys.readouterr().out
    assert f"(default {tuning.SETS})" in shown and f"(default {tuning.TRIALS})" in shown
    cfg = tuning.default_config()
    assert (cfg.run.sets, cfg.run.trials, cfg.run.seed) == (tuning.SETS, tuning.TRIALS, 0)
