"""The gymnax adapter: gymnax's own step on the same keys, the layer split, batch invariance."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxattn.core import learners as L
from jaxattn.core.mesh import cell_index, parent_cell
from jaxattn.tasks import classic_control as CC
from jaxattn.trainer.train import stack_learners, train

ENVS = tuple(CC.ENVIRONMENTS)


def _policy(name, obs, u, random_action):
    """A scripted policy (gymnax's observation order) that reaches each environment's ends:
    MountainCar and Acrobot pump energy (from the velocity's sign), CartPole balances; where
    ``u < 0.2`` a uniformly random action instead, so that the episodes differ."""
    if name == "mountaincar":
        a = jnp.where(obs[1] >= 0, 2, 0)
    elif name == "cartpole":
        a = jnp.where(obs[2] + 0.5 * obs[3] > 0, 1, 0)
    else:  # acrobot: torque against the first link's swing
        a = jnp.where(obs[4] >= 0, 0, 2)
    return jnp.where(u < 0.2, random_action, a).astype(jnp.int32)


@pytest.mark.parametrize("name, noise", [(n, 0.0) for n in ENVS] + [("acrobot", 0.5)])
def test_adapter_equals_gymnax_step_on_the_same_keys(name, noise):
    """Observations, rewards and ends of the adapter equal gymnax's own ``reset`` / ``step``
    (auto-reset included: its ``final_observation``) with the keys of ``draw_trial``, bit for
    bit, at every step up to the episode's end; both ends occur over the 6 episodes (goal or
    fall, and the time limit). Acrobot with torque noise draws from the step key, so there the
    step keys must match too."""
    import gymnax

    env, params = gymnax.make(CC.ENVIRONMENTS[name].gymnax_id)
    if noise:
        params = params.replace(torque_noise_max=noise)
    task, tp = CC.make(name, env_params=params)
    env = task.env
    wrap = jax.random.wrap_key_data

    @jax.jit
    def rollout(key):
        reset_noise, step_noise = task.draw_trial(key, tp)
        state = task.reset_from_noise(reset_noise, tp)
        g_obs, g_state = env.reset(wrap(reset_noise), tp)
        k_u, k_a = jax.random.split(jax.random.fold_in(key, 1))
        us = jax.random.uniform(k_u, (task.max_steps,))
        rand = jax.random.randint(k_a, (task.max_steps,), 0, task.n_actions)

        def body(carry, xs):
            state, g_state, g_obs, alive = carry
            noise, u, ra = xs
            a = _policy(name, g_obs, u, ra)
            seen, g_seen = task.observe(state, tp), g_obs
            state, r, done, success = task.step_from_noise(state, a, noise, tp)
            g_obs, g_state, g_r, term, trunc, info = env.step(wrap(noise), g_state, a, tp)
            want = term if task.success_on == "terminated" else trunc & ~term
            out = {
                "alive": alive,
                "obs": (seen, g_seen),
                "next": (state.obs, info["final_observation"]),
                "reward": (r, g_r),
                "done": (done, term | trunc),
                "success": (success, want),
                "term": term,
            }
            return (state, g_state, g_obs, alive & ~done), out

        carry = (state, g_state, g_obs, jnp.bool_(True))
        _, out = jax.lax.scan(body, carry, (step_noise, us, rand))
        return reset_noise, step_noise, state.obs, g_obs, out

    ends = {"terminated": 0, "truncated": 0}
    for trial in range(6):
        reset_noise, step_noise, obs0, g_obs0, out = rollout(jax.random.key(trial))
        assert reset_noise.dtype == jnp.uint32 and step_noise.shape == (task.max_steps, 2)
        np.testing.assert_array_equal(obs0, g_obs0)
        alive = np.asarray(out["alive"])
        steps = int(alive.sum())
        assert alive[:steps].all()  # alive until the end, then never again
        seen, g_seen = (np.asarray(x)[:steps] for x in out["obs"])
        np.testing.assert_array_equal(seen, g_seen[:, list(task.order)])
        for key in ("next", "reward", "done", "success"):
            ours, theirs = (np.asarray(x)[:steps] for x in out[key])
            np.testing.assert_array_equal(ours, theirs, err_msg=key)
        done = np.asarray(out["done"][0])[:steps]
        assert done[-1] and not done[:-1].any()  # the episode ends once, by the limit at latest
        ends["terminated" if bool(np.asarray(out["term"])[steps - 1]) else "truncated"] += 1
    if name == "cartpole":  # the balancer survives; random pushes may end episodes early
        assert ends["truncated"] >= 1
    else:
        assert ends["terminated"] >= 1


@pytest.mark.parametrize("name", ENVS)
def test_layer_split_positions_then_velocities_and_layer2_refines_layer1(name):
    """Layer 1 sees the positions, layer 2 adds the velocities (named gymnax state fields), and
    every layer-2 cell lies inside one layer-1 cell: the layer-1 cell of an observation is the
    parent of its layer-2 cell, and a change of a velocity alone never moves the layer-1 cell."""
    task, tp = CC.make(name)
    env = task.env
    spec = CC.ENVIRONMENTS[name]
    _, state = env.reset(jax.random.key(1), tp)
    vals = dict(zip(state.__dataclass_fields__, np.linspace(0.11, 0.37, 8), strict=False))
    state = state.replace(**{k: jnp.float32(v) for k, v in vals.items() if k != "time"})
    obs = np.asarray(env.get_obs(state, tp))
    s = {k: float(getattr(state, k)) for k in vals if k != "time"}
    if name == "mountaincar":
        expected = [s["position"], s["velocity"]]
    elif name == "cartpole":
        expected = [s["x"], s["theta"], s["x_dot"], s["theta_dot"]]
    else:
        a1, a2 = s["joint_angle1"], s["joint_angle2"]
        expected = [np.cos(a1), np.sin(a1), np.cos(a2), np.sin(a2)]
        expected += [s["velocity_1"], s["velocity_2"]]
    np.testing.assert_allclose(obs[list(task.order)], expected, rtol=1e-6)
    n_pos = spec.n_positions
    assert all("dot" not in n and "omega" not in n for n in spec.names[:n_pos])
    assert all("dot" in n or "omega" in n for n in spec.names[n_pos:])

    layers = L.Layers.of(task)
    m1, m2 = layers.meshes
    assert m1.cells == task.mesh.cells[:n_pos] and m2 == task.mesh
    rng = np.random.default_rng(0)
    lo, hi = np.asarray(task.mesh.low), np.asarray(task.mesh.high)
    x = lo + (hi - lo) * rng.uniform(-0.1, 1.1, (2000, len(lo)))  # edges clip too
    c1, c2 = np.asarray(cell_index(m1, x)), np.asarray(cell_index(m2, x))
    np.testing.assert_array_equal(np.asarray(parent_cell(m2, c2, n_pos)), c1)
    x2 = x.copy()
    x2[:, n_pos:] = lo[n_pos:] + (hi - lo)[n_pos:] * rng.uniform(0, 1, (2000, len(lo) - n_pos))
    np.testing.assert_array_equal(np.asarray(cell_index(m1, x2)), c1)
    assert len(np.unique(c2)) > len(np.unique(c1))  # the velocities do refine


def test_a_set_alone_equals_the_same_set_in_a_batch():
    """Set 2 trained alone (one chunk size) gives the same bits as set 2 of a batch of four
    (another chunk size): success, returns, tables; and the sets differ from each other."""
    task, tp = CC.make("cartpole")
    layers = L.Layers.of(task)
    pre = L.presets(2, [0.08, 0.08], [1, 1], 0.1, 1.0, 0.007)
    lp = jax.tree.map(lambda x: x[None], stack_learners(pre))
    tp = jax.tree.map(lambda x: x[None], tp)
    kw = dict(trials=6, seed=4, record_returns=True)
    batch = train(task, layers, tp, lp, list(pre), sets=4, chunk=6, **kw)
    alone = train(task, layers, tp, lp, list(pre), sets=1, set_ids=[2], chunk=4, **kw)
    np.testing.assert_array_equal(alone.success[:, 0], batch.success[:, 2])
    assert alone.returns[:, 0].tobytes() == batch.returns[:, 2].tobytes()
    assert (batch.returns >= 1).all() and len(np.unique(batch.returns)) > 3  # episode lengths
    for a, b in zip(alone.tables, batch.tables, strict=True):
        assert a[:, 0].tobytes() == b[:, 2].tobytes()
        assert np.abs(b).sum() > 0  # the tables did learn
    assert batch.tables[1][:, 0].tobytes() != batch.tables[1][:, 1].tobytes()
