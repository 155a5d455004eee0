"""The scripted reference, the rollout diagnosis and the sweep of the guiding task.

One module-scoped tiny training (2 sets, 2 episodes of 30 s, a traced sweep of two learner
configs in one trainer call), one run of one of its values alone, and one rollout of frozen
tables (3 MJX compiles in all).
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxattn.app import config as C
from jaxattn.core.draws import set_keys
from jaxattn.experiments import guiding, guiding_diagnosis, guiding_study
from jaxattn.tasks import guiding as G
from jaxattn.tasks.guiding.task import scripted_action

SETS, EPISODES = 2, 2


def tiny_cfg(**learner) -> C.GuidingExperiment:
    cfg = C.GuidingExperiment(
        task=C.GuidingConfig(time_limit=30.0),
        run=C.GuidingRunConfig(sets=SETS, episodes=EPISODES, chunk=EPISODES, seed=3),
    )
    return dataclasses.replace(cfg, learner=dataclasses.replace(cfg.learner, **learner))


def no_estimator(cfg):
    task = guiding.build(cfg)[0]
    return np.full((task.layer1_mesh.size, task.n_actions), np.nan, np.float32)


@pytest.fixture(scope="module")
def trained():
    """A sweep over two learner configs (learning, and alpha = 0: nothing learns) in one
    trainer call, and the second config trained alone."""
    learning, frozen = tiny_cfg(), tiny_cfg(alpha=(0.0, 0.0), gamma=0.9)
    table = no_estimator(learning)
    sweep = guiding_study.train_values(learning, [learning, frozen], None, table=table)
    alone = guiding_study.train_values(frozen, [frozen], None, table=table)
    return sweep, alone, table


def test_scripted_action_by_hand():
    env = G.GuidingParams()
    cage = np.asarray(env.geometry.cage_centre)
    other = np.array([0.0, -0.2])
    away = (other - cage) / np.linalg.norm(other - cage)  # behind the guided robot
    facing = lambda at: float(np.arctan2(*(other - at)[::-1]))  # noqa: E731
    behind = other + 0.35 * away
    state = G.state_from_poses(behind, facing(behind), other, 0.0, env)
    assert int(scripted_action(state, env)) == 1  # aligned: push toward the cage
    side = other + 0.35 * np.array([away[1], -away[0]])  # 90 deg clockwise of "behind"
    state = G.state_from_poses(side, facing(side), other, 0.0, env)
    assert int(scripted_action(state, env)) == 3  # orbit counter-clockwise, back to "behind"
    side = other + 0.35 * np.array([-away[1], away[0]])  # 90 deg counter-clockwise
    state = G.state_from_poses(side, facing(side), other, 0.0, env)
    assert int(scripted_action(state, env)) == 2  # clockwise
    state = G.state_from_poses(behind, facing(behind) + np.pi, other, 0.0, env)
    assert int(scripted_action(state, env)) == 5  # facing away: search for the target


@pytest.mark.timeout(1200)
def test_scripted_is_a_reference_that_never_learns(trained):
    (success, names, result), _, table = trained
    i = names.index("scripted")
    assert names == ("sarsa1", "sarsa2", "proposed", "random", "scripted")
    # the same episodes whether the learners learn (value 0) or not (value 1) ...
    np.testing.assert_array_equal(success[0, :, i], success[1, :, i])
    assert success[:, :, i].any()  # ... and it succeeds (within 30 s) in some of them
    # its tables are not even kept: only the L learners' are
    assert result.tables[0].shape[2] == 4
    # and each episode's outcome is that of the scripted policy alone on the episode's noise
    cfg = tiny_cfg()
    task, layers, _, lparams, _ = guiding.build(cfg)
    tparams = task.params(table, guiding.env_params(cfg))
    keys = set_keys(cfg.run.seed, range(SETS))
    task_keys = jax.vmap(lambda k: jax.random.fold_in(k, 0))(keys)  # the trainer's task stream
    zeros = tuple(np.zeros((SETS, n, task.n_actions), np.float32) for n in layers.sizes)
    lp = jax.tree.map(lambda x: jnp.repeat(x[0, 3:4], SETS, 0), lparams)  # random: epsilon 1
    stats = guiding_diagnosis.rollout(
        task, layers, tparams, zeros, lp, np.ones(SETS, np.int32), task_keys, keys, 4
    )
    np.testing.assert_array_equal(stats["counts"][:, :EPISODES, 2] > 0, success[0, :, i])


@pytest.mark.timeout(1200)
def test_reward_decomposition_adds_up_to_the_return(trained):
    (_, _, _), _, table = trained
    cfg = tiny_cfg()
    task, layers, _, lparams, _ = guiding.build(cfg)
    tparams = task.params(table, guiding.env_params(cfg))
    keys = set_keys(11, range(SETS))  # (the same shapes as above: no new compile)
    zeros = tuple(np.zeros((SETS, n, task.n_actions), np.float32) for n in layers.sizes)
    lp = jax.tree.map(lambda x: jnp.repeat(x[0, 3:4], SETS, 0), lparams)
    policy = np.array([1, 0], np.int32)  # scripted, random primitives
    stats = guiding_diagnosis.rollout(task, layers, tparams, zeros, lp, policy, keys, keys, 4)
    d = guiding_diagnosis.decomposition(stats, tparams.env)
    # the return accumulated from the arena's rewards equals the sum of its classified parts
    np.testing.assert_allclose(d["parts"].sum(-1), d["return"], rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(d["parts"][..., 0], 0.1 * stats["counts"][..., 0], rtol=1e-6)
    assert stats["counts"][..., 2].max() <= 1  # success ends the episode
    assert (stats["counts"][..., :2] > 0).any()  # the 0.1 and 1 rewards both occur here
    assert (stats["counts"][..., 2] > 0).any()
    # time in overlap and episode length are whole segments (1 s), at most the episode's length
    assert np.all(stats["overlap_s"] <= stats["seconds"])
    np.testing.assert_allclose(stats["seconds"] % 1.0, 0.0, atol=1e-5)
    # random primitives decide in cells; their action shares add up to their decisions
    np.testing.assert_array_equal(stats["actions"].sum(-1), stats["decisions"].sum(-1))
    assert stats["visited"].sum(-1).min() >= 1


@pytest.mark.timeout(1200)
def test_a_sweep_value_equals_its_own_run(trained):
    (success, names, result), (alone, names1, result1), _ = trained
    assert names == names1
    np.testing.assert_array_equal(success[1], alone[0])
    for a, b in zip(result.tables, result1.tables, strict=True):
        np.testing.assert_array_equal(a[1], b[0])
    assert np.all(result.tables[0][1] == 0)  # alpha = 0: nothing learned
    assert np.any(result.tables[0][0] != 0)  # the learning config did learn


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
