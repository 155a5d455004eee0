"""The learner API for those who import it: refusals of wrong arguments, list dims,
``stack_learners`` in ``jaxattn.core.learners``, and the one-transition helper against a hand
computation, and the README's quick start (an own task through the batched trainer)."""

import re
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_learners import _params as learner_params

from jaxattn.core import learners as L
from jaxattn.core.mesh import StateMesh
from jaxattn.trainer import train as T

README = Path(__file__).resolve().parents[1] / "README.md"


def _layers(dims=(1, 2)):
    # layer 1: 2 cells of x; layer 2: x (2 cells) x y (3 cells) = 6 cells; 3 actions.
    return L.Layers(StateMesh((0.0, 0.0), (1.0, 3.0), (2, 3)), dims, 3)


def _params(alpha=(0.5, 0.25), lam=(1.0, 1.0), eps=0.0, gamma=0.9, bias=0.007):
    return learner_params(alpha, lam, eps, gamma, bias)  # test_learners' helper, other defaults


def test_act_refuses_a_key_in_place_of_the_uniform():
    q = jnp.array([0.0, 1.0, 0.0])
    eps = jnp.float32(0.1)
    with pytest.raises(TypeError, match="act: u must be a float uniform in \\[0, 1\\), not a PRNG"):
        L.act(jax.random.key(0), q, eps)
    with pytest.raises(TypeError, match="got uint32 \\(a raw PRNG key\\?\\)"):
        L.act(jax.random.PRNGKey(0), q, eps)
    with pytest.raises(TypeError, match="got int32; draw it with jax.random.uniform"):
        L.act(jnp.int32(0), q, eps)
    with pytest.raises(ValueError, match=r"u of shape \(2,\) must broadcast to q's batch shape"):
        L.act(jnp.float32([0.2, 0.7]), q, eps)
    with pytest.raises(TypeError, match="not a PRNG key"):  # under jit too
        jax.jit(L.act)(jax.random.key(0), q, eps)
    # float uniforms pass: a Python float, a float32 scalar, one per row of a batch
    assert int(L.act(0.5, q, jnp.float32(0.0))) == 1
    assert int(jax.jit(L.act)(jnp.float32(0.5), q, jnp.float32(0.0))) == 1
    qs = jnp.array([[0.0, 1.0, 0.0], [2.0, 0.0, 0.0]])
    assert L.act(jnp.float32([0.5, 0.5]), qs, jnp.float32(0.0)).tolist() == [1, 0]


def test_stack_learners_lives_in_learners_and_train_reexports_it():
    assert T.stack_learners is L.stack_learners
    pre = L.presets(2, [0.08, 0.08], [1, 1], 0.1, 1.0, 0.007)
    stacked = L.stack_learners(pre)
    assert stacked.alpha.shape == (3, 2)
    want = np.float32([[0.08, 0], [0, 0.08], [0.08, 0.08]])
    np.testing.assert_array_equal(stacked.alpha, want)


def test_layers_accepts_a_list_of_dims():
    as_list, as_tuple = _layers([1, 2]), _layers((1, 2))
    assert as_list.dims == (1, 2) and as_list == as_tuple
    assert hash(as_list) == hash(as_tuple)  # static config: usable as a jit static argument
    assert jax.jit(lambda x, layers: L.layer_cells(layers, x), static_argnums=1)(
        jnp.float32([0.7, 1.2]), as_list
    ).tolist() == [1, 4]
    mesh = StateMesh([0.0, 0.0], [1.0, 3.0], [2, 3])  # lists too
    assert mesh == StateMesh((0.0, 0.0), (1.0, 3.0), (2, 3)) and hash(mesh)
    with pytest.raises(ValueError, match="layers: dims \\[1.5, 2\\] must be a sequence of integ"):
        _layers([1.5, 2])


def test_q_values_checks_shapes():
    layers, p = _layers(), _params()
    tables = L.init(layers)
    cells = jnp.int32([0, 1])
    assert L.q_values(tables, cells, p).tolist() == pytest.approx([0.007] * 3)
    with pytest.raises(ValueError, match=r"cells must be int \[2\] \(one cell per layer"):
        L.q_values(tables, jnp.int32([0, 1, 2]), p)
    with pytest.raises(ValueError, match=r"cells must be int \[2\]"):
        L.q_values(tables, jnp.float32([0, 1]), p)
    with pytest.raises(ValueError, match="must share one n_actions"):
        L.q_values((tables[0], jnp.zeros((6, 4))), cells, p)
    with pytest.raises(ValueError, match=r"tables must be K >= 1 arrays \[cells_k, n_actions\]"):
        L.q_values((tables[0].ravel(), tables[1]), cells, p)
    with pytest.raises(ValueError, match="params.lam must hold 2 values"):
        L.q_values(tables, cells, _params(lam=(1.0, 1.0, 1.0)))


def _hand_tables(layers):
    q1, q2 = L.init(layers)
    q1 = q1.at[0].set(jnp.array([0.5, -0.25, 0.0]))
    q2 = q2.at[1].set(jnp.array([0.125, 1.0, 0.0])).at[4].set(jnp.array([0.0, 0.0, 2.0]))
    return q1, q2


# (epsilon, u, terminal) -> (a', delta) by hand. Q(s, 0) = 0.5 + 0.125 + 0.007 = 0.632;
# Q(s', .) = (0, 0, 2) + 0.007: greedy a' = 2; with epsilon = 1 and u = 0.5 the explore draw
# picks candidate floor(0.5 * 3) = 1 of all three actions.
CASES = [
    (0.0, 0.3, False, 2, 1.0 + 0.9 * 2.007 - 0.632),
    (1.0, 0.5, False, 1, 1.0 + 0.9 * 0.007 - 0.632),
    (0.0, 0.3, True, 2, 1.0 - 0.632),
]


@pytest.mark.parametrize("jit", [False, True])
@pytest.mark.parametrize("eps,u,terminal,a_next,delta", CASES)
def test_transition_by_hand(jit, eps, u, terminal, a_next, delta):
    layers, p = _layers(), _params(eps=eps)
    tables = _hand_tables(layers)
    obs = jnp.float32([0.2, 1.5])
    cells, action = L.first_action(layers, tables, _params(eps=0.0), obs, jnp.float32(0.0))
    assert cells.tolist() == [0, 1]  # x cell 0, y cell 1
    assert int(action) == 1  # greedy on Q(s, .) = (0.632, 0.757, 0.007)
    step = jax.jit(L.transition, static_argnums=0) if jit else L.transition
    # the transition after taking a = 0 there (an exploring move), reward 1
    t = step(layers, tables, p, cells, jnp.int32(0), 1.0, jnp.float32([0.7, 1.2]), terminal, u)
    assert t.cells.tolist() == [1, 4]
    assert int(t.action) == a_next
    assert float(t.delta) == pytest.approx(delta, abs=1e-6)
    n1, n2 = t.tables
    assert float(n1[0, 0]) == pytest.approx(0.5 + 0.5 * delta, abs=1e-6)  # eq. 4
    assert float(n2[1, 0]) == pytest.approx(0.125 + 0.25 * delta, abs=1e-6)  # eq. 5
    changed1 = np.asarray(n1) != np.asarray(tables[0])
    changed2 = np.asarray(n2) != np.asarray(tables[1])
    assert changed1.sum() == 1 and changed1[0, 0] and changed2.sum() == 1 and changed2[1, 0]


def _readme_example() -> str:
    """The README's quick start: the first Python block of its section "The library"."""
    section = README.read_text().split("\n## The library\n", 1)[1]
    return re.search(r"```python\n(.*?)```", section, re.S).group(1)


def _always_right_success(slip=0.3, start=3, end=6, steps=12) -> float:
    """P(the chain's reference, always moving right, reaches ``end`` before 0 within ``steps``
    moves): the README's chain, by dynamic programming over the position."""
    p = np.zeros(end + 1)
    p[start], won = 1.0, 0.0
    for _ in range(steps):
        q = np.zeros_like(p)
        q[2:] += (1 - slip) * p[1:-1]  # from 1..end-1, one to the right
        q[:-2] += slip * p[1:-1]  # and one to the left
        won += q[end]
        q[0] = q[end] = 0.0  # the episode has ended there
        p = q
    return won


def test_readme_quick_start_trains_its_own_task():
    code = _readme_example()
    assert len(code.splitlines()) <= 25  # the README promises a short example
    ns: dict = {}
    exec(compile(code, "README.md", "exec"), ns)
    result = ns["result"]
    assert result.run_names == ("sarsa1", "sarsa2", "proposed", "right")
    s = np.stack([result.success_of(n)[0] for n in result.run_names], 1).astype(np.float64)
    assert s.shape == (8, 4, 1000)  # [sets, runs, trials]
    first, last = s[:, :, :100].mean(axis=(0, 2)), s[:, :, -100:].mean(axis=(0, 2))
    assert (last[:3] > first[:3] + 0.05).all(), (first, last)  # every learner learns
    # the reference does not learn: its success is the walk's, within 4 standard errors
    p = _always_right_success()
    assert abs(s[:, 3].mean() - p) < 4 * np.sqrt(p * (1 - p) / s[:, 3].size)
