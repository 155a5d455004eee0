"""Hand-computed learner updates (docs/spec.md §1, eqs. 4-5), under jit and without."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxattn.core import learners as L
from jaxattn.core.mesh import StateMesh


def _layers():
    # layer 1: 2 cells of x; layer 2: x (2 cells) x y (3 cells) = 6 cells; 3 actions.
    return L.Layers(StateMesh((0.0, 0.0), (1.0, 3.0), (2, 3)), (1, 2), 3)


def _params(alpha, lam, eps=0.1, gamma=0.9, bias=0.007):
    return L.LearnerParams(
        jnp.asarray(alpha, jnp.float32),
        jnp.asarray(lam, jnp.float32),
        jnp.float32(eps),
        jnp.float32(gamma),
        jnp.float32(bias),
    )


@pytest.mark.parametrize("jit", [False, True])
def test_td_update_by_hand(jit):
    layers = _layers()
    q1, q2 = L.init(layers)
    q1 = q1.at[0].set(jnp.array([0.5, -0.25, 0.0]))
    q2 = q2.at[1].set(jnp.array([0.125, 1.0, 0.0])).at[4].set(jnp.array([0.0, 0.0, 2.0]))
    p = _params([0.5, 0.25], [1.0, 1.0])
    cells = L.layer_cells(layers, jnp.array([0.2, 1.5]))  # x cell 0, y cell 1 -> (0, 1)
    assert cells.tolist() == [0, 1]
    next_cells = L.layer_cells(layers, jnp.array([0.7, 1.2]))  # (1, 4)
    assert next_cells.tolist() == [1, 4]

    def f(q1, q2):
        tables = (q1, q2)
        q_sa = L.q_values(tables, cells, p)[0]  # 0.5 + 0.125 + 0.007
        q_next = L.q_values(tables, next_cells, p)[2]  # 0 + 2 + 0.007
        delta = L.td_error(q_sa, 1.0, q_next, False, p.gamma)
        return L.update(tables, cells, 0, delta, p), delta

    f = jax.jit(f) if jit else f
    (n1, n2), delta = f(q1, q2)
    want = 1.0 + 0.9 * 2.007 - 0.632
    assert float(delta) == pytest.approx(want, abs=1e-6)
    assert float(n1[0, 0]) == pytest.approx(0.5 + 0.5 * want, abs=1e-6)
    assert float(n2[1, 0]) == pytest.approx(0.125 + 0.25 * want, abs=1e-6)
    # nothing else moved
    assert np.array_equal(np.asarray(n1).ravel()[1:], np.asarray(q1).ravel()[1:])
    mask = np.ones((6, 3), bool)
    mask[1, 0] = False
    assert np.array_equal(np.asarray(n2)[mask], np.asarray(q2)[mask])


def test_terminal_td_error_ignores_next_value():
    assert float(L.td_error(0.25, -1.0, 123.0, True, 0.9)) == pytest.approx(-1.25)


def test_presets_mask_layers():
    pre = L.presets(2, [0.08, 0.08], [1.0, 1.0], 0.1, 1.0, 0.007)
    assert list(pre) == ["sarsa1", "sarsa2", "proposed"]
    np.testing.assert_array_equal(pre["sarsa1"].alpha, np.float32([0.08, 0.0]))
    np.testing.assert_array_equal(pre["sarsa2"].lam, [0.0, 1.0])
    np.testing.assert_array_equal(pre["proposed"].alpha, np.float32([0.08, 0.08]))


@functools.partial(jax.jit, static_argnums=0)
def _transition(layers, tables, params, s, s2, a, a2, r, terminal):
    c, c2 = L.layer_cells(layers, s), L.layer_cells(layers, s2)
    q_sa = L.q_values(tables, c, params)[a]
    q2 = L.q_values(tables, c2, params)[a2]
    delta = L.td_error(q_sa, r, q2, terminal, params.gamma)
    return L.update(tables, c, a, delta, params)


def _sequence(params, layers, n=300, seed=0):
    """A fixed random sequence of transitions applied with shared TD errors (each transition
    one compiled call of the learner's functions)."""
    rng = np.random.default_rng(seed)
    tables = L.init(layers)
    for _ in range(n):
        s, s2 = rng.uniform(0, [1, 3], (2, 2)).astype(np.float32)
        a, a2 = int(rng.integers(3)), int(rng.integers(3))
        r = float(rng.choice([-1.0, 0.0, 1.0]))
        term = bool(rng.random() < 0.1)
        tables = _transition(layers, tables, params, s, s2, np.int32(a), np.int32(a2),
                             np.float32(r), term)  # fmt: skip
    return tables


def test_proposed_with_one_alpha_zero_is_plain_sarsa_bit_for_bit():
    layers = _layers()
    pre = L.presets(2, [0.08, 0.08], [1.0, 1.0], 0.1, 1.0, 0.007)
    s1 = _sequence(pre["sarsa1"], layers)
    p_a2 = _sequence(_params([0.08, 0.0], [1.0, 1.0], gamma=1.0), layers)
    assert np.array_equal(s1[0], p_a2[0]) and not np.any(p_a2[1])
    s2 = _sequence(pre["sarsa2"], layers)
    p_a1 = _sequence(_params([0.0, 0.08], [1.0, 1.0], gamma=1.0), layers)
    assert np.array_equal(s2[1], p_a1[1]) and not np.any(p_a1[0])
    # and the full learner differs from both
    full = _sequence(pre["proposed"], layers)
    assert not np.array_equal(full[0], s1[0])


def test_act_greedy_ties_are_uniform_and_exploration_is_epsilon():
    u = jax.random.uniform(jax.random.key(1), (200_000,))
    q = jnp.array([1.0, 3.0, 3.0])
    a = np.asarray(jax.vmap(lambda x: L.act(x, q, jnp.float32(0.1)))(u))
    freq = np.bincount(a, minlength=3) / a.size
    # P(a=0) = eps/3; P(1) = P(2) = (1 - eps)/2 + eps/3. 200k draws: sd <= 0.0012.
    np.testing.assert_allclose(freq, [0.1 / 3, 0.45 + 0.1 / 3, 0.45 + 0.1 / 3], atol=0.005)
    greedy = np.asarray(jax.vmap(lambda x: L.act(x, q, jnp.float32(0.0)))(u))
    assert set(np.unique(greedy)) == {1, 2}
    assert abs(np.mean(greedy == 1) - 0.5) < 0.005
    explore = np.asarray(jax.vmap(lambda x: L.act(x, q, jnp.float32(1.0)))(u))
    np.testing.assert_allclose(np.bincount(explore) / u.size, [1 / 3] * 3, atol=0.005)


def test_act_edges():
    q = jnp.array([0.0, 0.0, 0.0])
    # u just below 1 with eps = 0 picks the last of the ties, u = 0 the first
    assert int(L.act(jnp.float32(0.99999994), q, jnp.float32(0.0))) == 2
    assert int(L.act(jnp.float32(0.0), q, jnp.float32(0.0))) == 0
    assert int(L.act(jnp.float32(0.5), jnp.array([0.0, 1.0, 0.0]), jnp.float32(0.0))) == 1
