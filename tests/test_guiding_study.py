"""The guiding experiment's run, the scripted reference, the diagnosis (tables played by the
evaluation) and the sweep of the guiding task.

One module-scoped tiny ``reproduce guiding`` run (2 sets, 2 episodes of 30 s, its estimator
pre-learnt), a traced sweep of two learner configs in one trainer call (the run's config is its
first value), and the diagnosis's policies played by the evaluation on the training episodes and
on fresh ones (the same programs).
"""

import dataclasses
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest
from compiles import count_chunk_compiles

from jaxattn.app import config as C
from jaxattn.experiments import guiding, guiding_diagnosis, guiding_study
from jaxattn.files import run_folder
from jaxattn.files.outputs import RecoveryWarning
from jaxattn.files.resume import RunComplete, prepare_output
from jaxattn.tasks import guiding as G
from jaxattn.tasks.guiding.task import scripted_action

SETS, EPISODES = 2, 2
PLAYED = 2  # evaluation episodes per set of the replay and the diagnosis (the same programs)


def tiny_cfg(**learner) -> C.GuidingExperiment:
    cfg = C.GuidingExperiment(
        task=C.GuidingConfig(time_limit=30.0),
        estimator=C.EstimatorConfig(hours=0.05, worlds=8, holdout_steps=6),
        run=C.GuidingRunConfig(sets=SETS, episodes=EPISODES, chunk=EPISODES, seed=3),
    )
    return dataclasses.replace(cfg, learner=dataclasses.replace(cfg.learner, **learner))


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """``reproduce guiding`` of the learning config: its folder, its metrics and the number of
    chunk programs it compiled."""
    out = tmp_path_factory.mktemp("guiding") / "g"
    metrics, compiles = count_chunk_compiles(lambda: guiding.run(tiny_cfg(), out, progress=False))
    return out, metrics, compiles


@pytest.fixture(scope="module")
def trained(run):
    """A sweep over two learner configs (the run's, and alpha = 0: nothing learns) in one
    trainer call, with the run's estimator."""
    learning, frozen = tiny_cfg(), tiny_cfg(alpha=(0.0, 0.0), gamma=0.9)
    table, _ = guiding.estimator_table(learning, run[0])  # the run's, read back
    sweep = guiding_study.train_values(learning, [learning, frozen], None, table=table)
    return sweep, table


@jax.jit
def _scripted(guide_xy, guide_yaw, other_xy, env):
    """The scripted primitive in a state at rest with these poses (the guided robot's yaw 0)."""
    return scripted_action(G.state_from_poses(guide_xy, guide_yaw, other_xy, 0.0, env), env)


def test_scripted_action_by_hand():
    env = G.GuidingParams()
    cage = np.asarray(env.geometry.cage_centre)
    other = np.array([0.0, -0.2])
    away = (other - cage) / np.linalg.norm(other - cage)  # behind the guided robot
    facing = lambda at: float(np.arctan2(*(other - at)[::-1]))  # noqa: E731
    behind = other + 0.35 * away
    assert int(_scripted(behind, facing(behind), other, env)) == 1  # aligned: push to the cage
    side = other + 0.35 * np.array([away[1], -away[0]])  # 90 deg clockwise of "behind"
    assert int(_scripted(side, facing(side), other, env)) == 3  # orbit counter-clockwise
    side = other + 0.35 * np.array([-away[1], away[0]])  # 90 deg counter-clockwise
    assert int(_scripted(side, facing(side), other, env)) == 2  # clockwise
    # facing away: search for the target
    assert int(_scripted(behind, facing(behind) + np.pi, other, env)) == 5


def _policies(names, result, batch):
    """The policies the diagnosis plays of the learning config's final tables (no snapshots):
    each learner's behaviour and greedy policy, then random primitives on zero tables."""
    lps = {n: jax.tree.map(lambda x, i=i: np.asarray(x)[0, i], batch.lparams)
           for i, n in enumerate(batch.names)}  # fmt: skip
    out = []
    for n in ("sarsa1", "sarsa2", "proposed"):
        final = tuple(t[0, :, names.index(n)] for t in result.tables)
        out += [(final, lps[n]), (final, lps[n]._replace(epsilon=np.float32(0.0)))]
    zeros = tuple(np.zeros((SETS,) + t.shape[3:], np.float32) for t in result.tables)
    return out + [(zeros, lps["random"])]


@pytest.fixture(scope="module")
def replayed(trained):
    """The diagnosis's policies played on the training episodes (trial 0 on)."""
    (success, names, result), table = trained
    batch = guiding.build(tiny_cfg(), table)
    tp = jax.tree.map(lambda x: np.asarray(x)[0], batch.tparams)
    stats, refs = guiding_diagnosis.play(batch.task, batch.layers, tp,
                                         _policies(names, result, batch), seed=3, sets=SETS,
                                         episodes=PLAYED, trial0=0)  # fmt: skip
    return stats, refs, tp


@pytest.mark.timeout(1200)
def test_scripted_is_a_reference_that_never_learns(trained, replayed):
    (success, names, result), _ = trained
    i = names.index("scripted")
    assert names == ("sarsa1", "sarsa2", "proposed", "random", "scripted")
    # the same episodes whether the learners learn (value 0) or not (value 1) ...
    np.testing.assert_array_equal(success[0, :, i], success[1, :, i])
    assert success[:, :, i].any()  # ... and it succeeds (within 30 s) in some of them
    # its tables are not even kept: only the L learners' are
    assert result.tables[0].shape[2] == 4
    # and each episode's outcome is that of the scripted policy alone, played by the evaluation
    # on the same trials (the first two of the replay are the training's)
    _, refs, _ = replayed
    np.testing.assert_array_equal(refs["scripted"]["counts"][:, :EPISODES, 2] > 0,
                                  success[0, :, i])  # fmt: skip


@pytest.mark.timeout(1200)
def test_reward_decomposition_adds_up_to_the_return(replayed):
    stats, refs, tp = replayed
    for s in (stats[-1], refs["scripted"]):  # random primitives, scripted
        d = guiding_diagnosis.decomposition(s, tp.env)
        # the return accumulated from the arena's rewards equals the sum of its classified parts
        np.testing.assert_allclose(d["parts"].sum(-1), d["return"], rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(d["parts"][..., 0], 0.1 * s["counts"][..., 0], rtol=1e-6)
        assert s["counts"][..., 2].max() <= 1  # success ends the episode
        # time in overlap and episode length are whole segments (1 s), at most the episode's
        assert np.all(s["overlap_s"] <= s["seconds"])
        np.testing.assert_allclose(s["seconds"] % 1.0, 0.0, atol=1e-5)
        assert s["decisions"].min() >= 1 and np.all(s["decisions"] <= s["seconds"])
        assert np.all(s["start_guided_cage_m"] > 0) and np.all(s["start_robots_m"] >= 0.4)
    both = np.concatenate([stats[-1]["counts"], refs["scripted"]["counts"]])
    assert (both[..., :2] > 0).any(axis=(0, 1)).all()  # the 0.1 and 1 rewards both occur
    assert (refs["scripted"]["counts"][..., 2] > 0).any()


@pytest.mark.timeout(1200)
def test_the_diagnosis_plays_fresh_episodes_of_every_policy(trained, replayed):  # noqa: ARG001
    """diagnosis.json's numbers on fresh evaluation episodes (trials no training reaches), by the
    same programs as the replay (compiled once: the compilation cache)."""
    (success, names, result), table = trained
    batch = guiding.build(tiny_cfg(), table)
    result = dataclasses.replace(result, snapshots={1: result.tables})  # as if after episode 1
    d = guiding_diagnosis.diagnosis(batch.task, batch.layers, batch.tparams, batch.lparams,
                                    names, result, success[0], PLAYED, 3)  # fmt: skip
    assert d["eval_episodes_per_set"] == PLAYED and d["sets"] == SETS and d["snapshots"] == [1]
    for n in ("sarsa1", "sarsa2", "proposed"):  # the final tables again: their greedy success
        p = d["policies"][n]
        assert p["greedy_success_at"]["1"] == p["greedy"]["success"]
        assert p["table_change"]["1->2"]["greedy_changed"] in (0.0, None)
    assert set(d["policies"]) == set(names)
    for n in ("sarsa1", "sarsa2", "proposed"):
        p = d["policies"][n]
        assert {"behaviour", "greedy", "table_change"} <= set(p)
        assert 0 <= p["greedy"]["success"]["mean"] <= 1
        shares = [v for v in p["behaviour"]["return_share"].values() if v is not None]
        assert not shares or abs(sum(shares) - 1) < 1e-6
    assert "success_by_start" in d["policies"]["scripted"]
    assert set(d["paired_greedy_success"]) == {"proposed-sarsa1", "proposed-sarsa2",
                                               "sarsa1-sarsa2"}  # fmt: skip


@pytest.mark.timeout(1200)
def test_a_sweep_value_equals_its_own_run(run, trained):
    """The sweep's first value is the run's config: the run's final train state, bit for bit."""
    (success, names, result), _ = trained
    cfg = guiding.prepare(tiny_cfg())
    state = prepare_output(run[0], guiding.EXPERIMENT.identity(cfg), force=False, resume=True)
    assert state.trial == EPISODES
    np.testing.assert_array_equal(success[0], state.success[0])
    for a, b in zip(result.tables, state.tables, strict=True):
        np.testing.assert_array_equal(a[0], b[0])
    assert np.all(result.tables[0][1] == 0)  # alpha = 0: nothing learned
    assert np.any(result.tables[0][0] != 0)  # the learning config did learn


@pytest.mark.timeout(1200)
def test_the_run_compiles_once_and_writes_valid_metrics(run, monkeypatch):
    out, metrics, chunk_compiles = run
    assert chunk_compiles == 1
    saved = json.loads((out / "metrics.json").read_text())
    assert saved == json.loads(json.dumps(metrics))
    names = ["sarsa1", "sarsa2", "proposed", "random", "scripted"]
    assert list(saved) == [
        "task", "config", "sets", "trials", "success_rate", "success_std", "final_success",
        "final_success_se", "timing", "versions",
    ]  # fmt: skip
    assert saved["task"] == "guiding" and saved["trials"] == EPISODES and saved["sets"] == SETS
    for key in ("success_rate", "success_std"):
        assert list(saved[key]) == names
        assert all(len(v) == EPISODES and all(0 <= x <= 1 for x in v)
                   for v in saved[key].values())  # fmt: skip
    assert all(0 <= saved["final_success"][n] <= 1 for n in names)
    est = json.loads((out / "estimator.json").read_text())
    assert est["simulated_hours"] >= 0.05 and est["held_out"]["samples"] > 0
    assert (out / "fig8.png").stat().st_size > 10_000
    # a second run of the same config reads the estimator back instead of filling it again
    import jaxattn.tasks.guiding.task as guiding_task

    monkeypatch.setattr(guiding_task, "random_primitives", lambda *a: pytest.fail("filled"))
    _, report = guiding.estimator_table(tiny_cfg(), out)
    assert report["simulated_hours"] == est["simulated_hours"]


def test_a_damaged_finished_run_is_written_again_to_the_same_numbers(run, tmp_path):
    """The guiding run's folder is sealed; with metrics.json deleted and the estimator's record
    cut short, a resume writes them again from the final train state (no episode is played
    again), and a resume after that finds the run complete."""
    out, metrics, _ = run
    assert run_folder.damage(out) is None
    copy = tmp_path / "g"
    shutil.copytree(out, copy)
    (copy / "metrics.json").unlink()
    (copy / "estimator.json").write_text("{")
    assert run_folder.damage(copy) == "estimator.json is damaged (its digest does not match " \
        "manifest.json)"  # fmt: skip
    with pytest.warns(RecoveryWarning, match="estimator.json is damaged .*; writing the run's"):
        again = guiding.run(tiny_cfg(), copy, progress=False, resume=True)
    assert again["timing"]["resumed_from_trial"] == EPISODES
    strip = lambda m: {k: v for k, v in json.loads(json.dumps(m)).items() if k != "timing"}  # noqa: E731
    assert strip(again) == strip(metrics)
    assert json.loads((copy / "estimator.json").read_text()) == json.loads(
        (out / "estimator.json").read_text()
    )
    assert run_folder.damage(copy) is None
    with pytest.raises(RunComplete):
        guiding.run(tiny_cfg(), copy, progress=False, resume=True)


ONE_CORE_ESTIMATOR = """
import json, os, sys, tempfile
os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})  # before XLA sizes its thread pool
sys.path.insert(0, sys.argv[1])
from test_guiding_study import tiny_cfg
from jaxattn.experiments import guiding
with tempfile.TemporaryDirectory() as folder:
    print(json.dumps(guiding.estimator_table(tiny_cfg(), folder)[1]))
"""


@pytest.mark.timeout(600)
def test_the_estimator_and_its_statistics_do_not_depend_on_cores_or_devices(run):
    """The estimator made on one core as two CPU devices, compiled afresh (no compilation
    cache), reports what the run's (every core, one device) wrote to estimator.json, bit for
    bit: its table's counts and its held-out statistics."""
    env = {k: v for k, v in os.environ.items() if k != "JAX_COMPILATION_CACHE_DIR"}
    env["XLA_FLAGS"] = f"{env.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count=2"
    tests = str(Path(__file__).parent)
    one = subprocess.run([sys.executable, "-c", ONE_CORE_ESTIMATOR, tests], env=env,
                         capture_output=True, text=True, check=True)  # fmt: skip
    got = json.loads(one.stdout.splitlines()[-1])
    want = json.loads((run[0] / "estimator.json").read_text())
    del want["config"], want["fill_s_compile_included"], got["fill_s_compile_included"]
    assert got == want
    assert want["held_out"]["samples"] > 0 and want["held_out"]["estimator_mae"] > 0


def test_sweep_parsing_and_learnability():
    cfg = C.GuidingExperiment()
    assert guiding_study.parse_sweep(cfg, "learner.gamma=1,0.9") == ("learner.gamma", [1.0, 0.9])
    name, values = guiding_study.parse_sweep(cfg, "task.feature_bins=2,3,2,2,3,1,1;3,3,2,2,3,2,2")
    assert name == "task.feature_bins" and values[1] == (3, 3, 2, 2, 3, 2, 2)
    assert guiding_study.is_traced("learner.gamma") and not guiding_study.is_traced(
        "task.time_limit"
    )
    with pytest.raises(C.ConfigError, match="distinct"):
        guiding_study.parse_sweep(cfg, "learner.gamma=1,1")
    names = ("sarsa1", "sarsa2", "proposed", "random", "scripted")
    s = np.zeros((2, 5, 10), bool)
    s[:, 4, :5] = True  # scripted: 0.5
    s[0, 1, -1] = True  # sarsa2: last 10 % (1 episode) of 2 sets: 0.5
    s[:, 2, -1] = True  # proposed 1.0: not a single-layer learner, not counted
    from jaxattn.core.analysis import success_metrics

    final = success_metrics(s, names, 10)["final_success"]
    assert guiding_diagnosis.learnability(final, s, names) == pytest.approx(1.0)
    summary = guiding_study.value_summary(s, names)
    assert summary["paired_final_success"]["sarsa2-proposed"]["mean"] == pytest.approx(-0.5)
    assert summary["paired_final_success"]["sarsa2-proposed"]["se"] == pytest.approx(0.5)
