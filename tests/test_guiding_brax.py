"""brax's wrappers reset and step the registered 'jaxattn_guiding' environment."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from brax import envs
from brax.envs.wrappers import training

import jaxattn.tasks.guiding.brax_env as brax_env
from jaxattn.tasks import guiding


def test_registered():
    env = envs.get_environment(brax_env.ENV_NAME)
    assert isinstance(env, brax_env.GuidingBraxEnv)
    assert env.observation_size == 7 and env.action_size == guiding.N_ACTIONS


@pytest.mark.timeout(300)
def test_vmap_episode_autoreset_wrappers():
    worlds, length = 4, 3
    env = envs.create(brax_env.ENV_NAME, episode_length=length, batch_size=worlds)
    assert isinstance(env, training.AutoResetWrapper)
    assert isinstance(env.env, training.VmapWrapper)
    assert isinstance(env.env.env, training.EpisodeWrapper)
    reset = jax.jit(env.reset)
    step = jax.jit(env.step)
    state = reset(jax.random.PRNGKey(0))
    assert state.obs.shape == (worlds, 7)
    np.testing.assert_array_equal(np.asarray(state.pipeline_state.time), 0.0)
    # brax's trainers emit score vectors: their argmax is the primitive (A0 lasts 1 s).
    scores = lambda a: jax.nn.one_hot(jnp.full(worlds, a, jnp.int32), guiding.N_ACTIONS)  # noqa: E731
    for t in range(1, length + 1):
        state = step(state, scores(0))
        assert state.obs.shape == (worlds, 7) and state.reward.shape == (worlds,)
        assert np.isin(np.round(np.asarray(state.reward), 4), [0.0, 0.1, 1.0, 10.0]).all()
        if t < length:
            np.testing.assert_allclose(np.asarray(state.pipeline_state.time), float(t))
    # The episode wrapper ends every world at its length; the auto-reset restores the start.
    np.testing.assert_array_equal(np.asarray(state.done), 1.0)
    np.testing.assert_array_equal(np.asarray(state.info["truncation"]), 1.0)
    np.testing.assert_array_equal(np.asarray(state.pipeline_state.time), 0.0)
    np.testing.assert_array_equal(
        np.asarray(state.pipeline_state.data.qpos),
        np.asarray(state.info["first_pipeline_state"].data.qpos),
    )
    state = step(state, scores(6))  # A6 lasts 5 s
    np.testing.assert_allclose(np.asarray(state.pipeline_state.time), 5.0)
    assert np.asarray(state.info["steps"]).tolist() == [1.0] * worlds
    assert step._cache_size() == 1
    # Integer primitives are accepted too: traced (not compiled again), they give a state of the
    # same structure, shapes and dtypes.
    ints = jax.eval_shape(env.step, state, jnp.full(worlds, 6, jnp.int32))
    assert jax.tree.structure(ints) == jax.tree.structure(state)
    assert all(a.shape == b.shape and a.dtype == b.dtype for a, b in
               zip(jax.tree.leaves(ints), jax.tree.leaves(state), strict=True))  # fmt: skip


@pytest.mark.timeout(600)
def test_brax_ppo_trains_on_the_arena(tmp_path):
    """brax's own PPO trainer runs on 'jaxattn_guiding' (a CPU smoke run: 2 worlds, 3-primitive
    episodes) and reports a success rate per evaluation (one: brax's evaluation at step 0 is a
    program of its own, compiled again for the trained parameters' sharding)."""
    from jaxattn.experiments import guiding_ppo

    rec = guiding_ppo.run(
        tmp_path, seconds=1e9, envs=2, timesteps=8, episode_length=3, evals=1, eval_envs=2,
        unroll_length=2, batch_size=2, minibatches=1,
    )  # fmt: skip
    assert rec["stopped"] == "timesteps"
    saved = json.loads((tmp_path / "ppo.json").read_text())
    assert saved["final_success"] == rec["final_success"]
    steps = [r["env_steps"] for r in saved["evals"]]
    assert len(steps) == 1 and steps[0] >= 8
    for r in saved["evals"]:
        assert 0.0 <= r["episode_success"] <= 1.0
        # each 3-primitive episode's return is a sum of the paper's rewards, at most 3 x 10
        assert 0.0 <= r["episode_reward"] <= 30.0
