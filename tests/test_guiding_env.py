"""The guiding environment at primitive level: durations, rewards, termination, vmapped runs;
the same bits under the suite's compiler flag as under XLA's defaults."""

import hashlib
import math
import os
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxattn.tasks import guiding
from jaxattn.tasks.guiding.model import GEOMETRY

PARAMS = guiding.GuidingParams()
REWARDS = {0.0, PARAMS.reward_overlap, PARAMS.reward_toward, PARAMS.reward_success}


def _stack(*states):
    return jax.tree.map(lambda *x: jnp.stack(x), *states)


# One compiled program steps the two worlds of every check below (the arena's params are an
# argument, so a time limit of a check's own compiles nothing new), one more the asynchronous
# API. Their inputs are committed to the device, as their outputs are, so that a call on a
# previous call's outputs finds the same executable.
_DEVICE = jax.devices()[0]
_step2 = jax.jit(jax.vmap(guiding.step_with_noise, in_axes=(0, 0, 0, None)))
_astep2 = jax.jit(jax.vmap(guiding.async_step_with_noise, in_axes=(0, 0, 0, None)))


def _on_device(*trees):
    return jax.device_put(trees, _DEVICE)


def _step(noise, states, actions, params=PARAMS):
    """``guiding.step_with_noise`` of two worlds, noise and actions per world."""
    return _step2(*_on_device(noise, states, jnp.asarray(actions, jnp.int32), params))


_reset = jax.jit(jax.vmap(guiding.reset, in_axes=(0, None)))
_renew = jax.jit(lambda done, fresh, s: jax.tree.map(
    lambda f, x: jnp.where(done.reshape((-1,) + (1,) * (x.ndim - 1)), f, x), fresh, s))  # fmt: skip


def _noise(keys):
    """The draws ``guiding.step`` makes of each world's key."""
    return jax.vmap(guiding.draw_noise)(keys)


def _run2(states, actions, seed=0):
    keys = jax.random.split(jax.random.PRNGKey(seed), 2)
    return _step(_noise(keys), _stack(*states), actions)


def test_public_api():
    assert guiding.N_ACTIONS == 8 == len(guiding.PRIMITIVES)
    assert guiding.DURATIONS == (1.0, 1.0, 2.0, 2.0, 1.0, 1.0, 5.0, 1.0)
    assert guiding.ticks_per_primitive(PARAMS) == (10, 10, 20, 20, 10, 10, 50, 10)
    s = jax.jit(guiding.reset)(jax.random.PRNGKey(0), PARAMS)  # (jitted: eager is slower)
    obs = jax.jit(guiding.observe)(s, PARAMS)
    assert obs.shape == (guiding.OBSERVATION_SIZE,) and obs.dtype == jnp.float32


@pytest.mark.timeout(300)
def test_each_world_runs_exactly_its_primitive_duration():
    s = guiding.reset(jax.random.PRNGKey(1), PARAMS)
    for a, b in ((0, 6), (2, 7), (3, 1), (4, 5)):
        new, obs, reward, done, info = _run2((s, s), (a, b))
        sim = np.asarray(new.data.time - _stack(s, s).data.time)
        np.testing.assert_allclose(sim, [guiding.DURATIONS[a], guiding.DURATIONS[b]], atol=1e-4)
        np.testing.assert_allclose(np.asarray(info["duration"]), sim, atol=1e-4)
        np.testing.assert_allclose(np.asarray(new.time), sim, atol=1e-4)
        assert np.asarray(new.steps).tolist() == [1, 1]
    assert _step2._cache_size() == 1  # one compile for every action and state


def _pose_state(guide_xy, guide_yaw, other_xy, other_yaw):
    return guiding.state_from_poses(guide_xy, guide_yaw, other_xy, other_yaw, PARAMS)


@pytest.mark.timeout(300)
def test_rewards_in_crafted_states():
    # Guided robot in front of the cage in the image: A0 (stay) -> 0.1, A1 (toward) -> 1.
    front = _pose_state((0.0, -0.5), math.pi / 2, (0.0, 0.0), math.pi / 2)
    assert bool(guiding.camera(front, PARAMS).overlap)
    new, obs, reward, done, info = _run2((front, front), (0, 1))
    np.testing.assert_allclose(np.asarray(reward), [0.1, 1.0], atol=1e-6)
    assert np.asarray(info["moved_toward"]).tolist() == [False, True]
    assert not np.asarray(done).any()
    # Guided robot inside the cage, seen through the opening: success, 10, episode over.
    inside = _pose_state((0.0, -0.1), math.pi / 2, (0.0, 0.5), math.pi / 2)
    away = _pose_state((0.5, -0.5), 0.0, (0.0, 0.5), math.pi / 2)  # looking away from it
    new, obs, reward, done, info = _run2((inside, away), (0, 0))
    np.testing.assert_allclose(np.asarray(reward), [10.0, 0.0], atol=1e-6)
    assert np.asarray(done).tolist() == [True, False]
    assert np.asarray(info["success"]).tolist() == [True, False]
    assert float(obs[0, 1]) == pytest.approx(float(info["target_image_x"][0]))
    assert float(obs[1, 1]) == -1.0


def _key_with_turn_sign(sign):
    for i in range(100):
        key = jax.random.PRNGKey(i)
        if float(guiding.draw_noise(key).turn_sign) == sign:
            return key
    raise AssertionError("no key found")


@pytest.mark.timeout(300)
def test_random_turn_enters_through_the_step_key():
    # Guiding robot across the guided robot's path: both front IR fire, the guided robot turns
    # in place, left or right by the step's one random draw (GuidingNoise.turn_sign).
    blocked = _pose_state((0.25, 0.0), math.pi / 2, (0.0, 0.0), 0.0)
    keys = jnp.stack([_key_with_turn_sign(1.0), _key_with_turn_sign(-1.0)])
    new, *_ = _step(_noise(keys), _stack(blocked, blocked), [0, 0])
    yaw = np.asarray(new.data.qpos[:, 6])
    assert yaw[0] > 0.3 and yaw[1] < -0.3  # turned left, turned right
    xy = np.asarray(new.data.qpos[:, 4:6])
    assert np.abs(xy).max() < 0.02  # in place
    assert _step2._cache_size() == 1


def test_reset_poses():
    keys = jax.random.split(jax.random.PRNGKey(5), 256)
    s = _reset(keys, PARAMS)
    q = np.asarray(s.data.qpos)
    guide, other = q[:, 0:2], q[:, 4:6]
    assert np.linalg.norm(guide - other, axis=1).min() >= 0.4 - 1e-6
    assert np.abs(q[:, [0, 1, 4, 5]]).max() <= 0.6 + 1e-6
    assert other[:, 1].max() <= 0.15 + 1e-6  # outside the cage
    np.testing.assert_array_equal(np.asarray(s.time), 0.0)


@pytest.mark.timeout(420)
def test_random_primitives_in_vmapped_worlds():
    """1,000 random primitives, two worlds at a time (the module's step program), each world
    reset when its episode ends."""
    worlds, primitives = 2, 500  # 1,000 random primitives
    params = PARAMS
    keys = jax.random.split(jax.random.PRNGKey(42), primitives + 1)
    states = _reset(jax.random.split(keys[0], worlds), params)
    rows = []
    for key in keys[1:]:
        k_a, k_s, k_r = jax.random.split(key, 3)
        actions = jax.random.randint(k_a, (worlds,), 0, guiding.N_ACTIONS)
        states, obs, reward, done, info = _step(_noise(jax.random.split(k_s, worlds)), states,
                                                actions, params)  # fmt: skip
        rows.append(dict(reward=reward, done=done, success=info["success"], time=info["time"],
                         obs=obs, qpos=states.data.qpos, qvel=states.data.qvel))  # fmt: skip
        if np.asarray(done).any():
            states = _renew(done, _reset(jax.random.split(k_r, worlds), params), states)
    out = {k: np.stack([np.asarray(r[k]) for r in rows]) for k in rows[0]}
    assert _step2._cache_size() == 1
    assert out["reward"].shape == (primitives, worlds)
    for name in ("qpos", "qvel", "obs", "reward"):
        assert np.isfinite(out[name]).all(), name
    # Robots inside the walls (hull radius in from each wall, less the contacts' softness).
    limit = GEOMETRY.field_half - GEOMETRY.hull_radius + 0.03
    assert np.abs(out["qpos"][..., [0, 1, 4, 5]]).max() < limit
    assert np.abs(out["qvel"][..., [0, 1, 4, 5]]).max() < 1.0  # commanded at most 0.2 m/s
    rewards = np.unique(out["reward"])
    assert all(np.isclose(r, list(REWARDS), atol=1e-6).any() for r in rewards), rewards
    obs = out["obs"]
    assert (((obs >= 0) & (obs <= 1)) | (obs == -1)).all()
    assert (obs[..., 0] >= 0).all()  # the neck is always known
    # Episodes end exactly on success or on the time limit, and every world saw an end.
    done, success, time = out["done"], out["success"], out["time"]
    at_limit = time >= params.time_limit - 1e-4
    np.testing.assert_array_equal(done, success | at_limit)
    assert (out["reward"][success] == params.reward_success).all()
    assert (out["reward"][~success] < params.reward_success).all()
    assert done.any(axis=0).all()
    assert time.max() < params.time_limit + max(guiding.DURATIONS)


@pytest.mark.timeout(420)
def test_asynchronous_segments_equal_whole_primitives():
    """Each world runs its own primitives segment by segment (1 s), starting the next when its
    last one ends: the same states, rewards, ends and times as ``step`` on the same draws."""
    worlds, n = 2, 5
    params = guiding.GuidingParams(time_limit=9.0)  # world 0 reaches the limit mid-sequence
    assert guiding.segment_ticks(params) == 10 and guiding.segment_seconds(params) == 1.0
    assert guiding.max_segments(params) == 8 + 5  # last start at 8 s, then A6's 5 s
    actions = np.array([[6, 0, 2, 6, 1],  # long and short primitives side by side
                        [0, 3, 4, 5, 7]])  # fmt: skip
    signs = np.where(np.random.default_rng(3).random((worlds, n)) < 0.5, 1.0, -1.0)
    signs = signs.astype(np.float32)
    keys = jax.random.split(jax.random.PRNGKey(9), worlds)
    s0 = _reset(keys, params)
    step = lambda z, s, a: _step(guiding.GuidingNoise(z), s, a, params)  # noqa: E731
    astep = lambda z, s, a: _astep2(*_on_device(guiding.GuidingNoise(z), s, a, params))  # noqa: E731
    want, s = [], s0
    for i in range(n):
        s, obs, r, d, info = step(signs[:, i], s, actions[:, i])
        want.append(jax.tree.map(np.asarray, (s.data.qpos, obs, r, d, s.time, info["success"])))

    a = jax.vmap(lambda s: guiding.as_async(s, params))(s0)
    assert np.asarray(jax.vmap(guiding.decides)(a)).all()
    k = np.zeros(worlds, int)
    got = [[] for _ in range(worlds)]
    longest = max(sum(guiding.DURATIONS[x] for x in row) for row in actions)
    for _ in range(int(longest)):
        idx = np.minimum(k, n - 1)
        dec = np.asarray(jax.vmap(guiding.decides)(a))
        a, obs, r, d, info = astep(signs[range(worlds), idx], a, actions[range(worlds), idx])
        ended = np.asarray(info["ended"])
        np.testing.assert_array_equal(np.asarray(info["decided"]), dec)
        assert (np.asarray(r)[~ended] == 0).all() and not np.asarray(d)[~ended].any()
        for w in np.nonzero(ended)[0]:
            if k[w] < n:
                got[w].append(jax.tree.map(lambda x, w=w: np.asarray(x)[w], (
                    a.env.data.qpos, obs, r, d, a.env.time, info["success"])))  # fmt: skip
            k[w] += 1
    assert (k >= n).all()
    for w in range(worlds):
        for i in range(n):
            for g, x in zip(got[w][i], want[i], strict=True):
                np.testing.assert_array_equal(g, x[w], err_msg=f"world {w}, primitive {i}")
    assert np.asarray([x[3] for x in want]).any()  # the time limit was reached
    assert _step2._cache_size() == 1 and _astep2._cache_size() == 1  # one program each


def fingerprint() -> str:
    """SHA-256 (16 hex digits) of two worlds stepped through every primitive: their states,
    observations, rewards and ends."""
    s = _reset(jax.random.split(jax.random.PRNGKey(5), 2), PARAMS)
    out = []
    for i, actions in enumerate(((0, 6), (2, 7), (3, 1), (4, 5))):
        s, obs, reward, done, _ = _step(_noise(jax.random.split(jax.random.PRNGKey(i), 2)), s,
                                        actions)  # fmt: skip
        out += [s.data.qpos, s.data.qvel, obs, reward, done]
    return hashlib.sha256(b"".join(np.asarray(x).tobytes() for x in out)).hexdigest()[:16]


# The arena's fingerprint with requirements.lock's packages: like the capture task's golden
# checksum, it changes when a package (or the code) changes what the arena computes.
ARENA_FINGERPRINT = "fa3be967722ddc8a"


def test_the_arenas_fingerprint_is_pinned():
    assert fingerprint() == ARENA_FINGERPRINT


@pytest.mark.timeout(300)
def test_the_suites_compiler_flag_computes_the_arenas_numbers():
    """The suite compiles with XLA's legacy CPU fusion emitters (conftest.py); a process with
    XLA's defaults steps the arena to the same bits."""
    from conftest import TEST_XLA_FLAG

    flags = os.environ["XLA_FLAGS"]
    assert TEST_XLA_FLAG in flags
    env = dict(os.environ, XLA_FLAGS=flags.replace(TEST_XLA_FLAG, "").strip())
    env.pop("JAX_COMPILATION_CACHE_DIR")  # compiled anew, not read from the suite's cache
    code = "import test_guiding_env as t; print(t.fingerprint())"
    here = Path(__file__).parent
    run = subprocess.run([sys.executable, "-c", code], cwd=here, env=env, capture_output=True,
                         text=True, timeout=280)  # fmt: skip
    assert run.returncode == 0, run.stderr[-3000:]
    assert run.stdout.strip() == fingerprint()
