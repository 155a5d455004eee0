"""The competitive K-layer learner of the paper (§II, eqs. 4-5) and its SARSA baselines.

A learner owns K Q-tables over nested meshes: layer 1 sees the first ``layer_dims[0]``
observation dimensions, layer k the first ``layer_dims[k-1]`` (each layer adds dimensions to the
one before). The total value used for action choice *and* the TD target is

    Q(s, a) = sum_k lam_k * Q_k[s_k, a] + b                                   (paper §III.A)

and one shared on-policy TD error ``delta = r + gamma * Q(s', a') - Q(s, a)`` (``r - Q(s, a)`` at a
terminal transition) updates every layer, ``Q_k[s_k, a] += alpha_k * delta`` (eqs. 4, 5).

The paper's three systems are presets of that one learner (:func:`presets`): ``sarsak`` has
``alpha = lam = 0`` on every layer but layer k, and ``proposed`` uses all layers (with K = 3,
``proposed2`` uses layers 1 and 2, SPEC §2.1). Because an inactive table stays exactly zero,
``proposed`` with ``alpha_2 = 0`` computes bit for bit what ``sarsa1`` computes.

Everything here is a single-run pure function; the trainer (:mod:`jaxattn.train`) vmaps them.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import jax.numpy as jnp

from jaxattn.mesh import Mesh, cell_index

Tables = tuple  # tuple of K float32 arrays, layer k shaped [layers.sizes[k], n_actions]


@dataclass(frozen=True)
class Layers:
    """Static description of K nested layers over one observation mesh.

    Attributes:
      mesh: the mesh over every observation dimension the deepest layer uses.
      dims: for each layer, how many leading observation dimensions it sees (strictly increasing,
        the last equal to ``mesh.ndim``). The paper's system is ``dims=(2, 3)`` on the capture task:
        layer 1 = (dx, dy), layer 2 = (dx, dy, ydot).
      n_actions: number of discrete actions.
    """

    mesh: Mesh
    dims: tuple[int, ...]
    n_actions: int

    def __post_init__(self):
        if not self.dims or any(b <= a for a, b in zip(self.dims, self.dims[1:], strict=False)):
            raise ValueError(f"layers: dims {self.dims} must be non-empty and strictly increasing")
        if self.dims[0] < 1 or self.dims[-1] != self.mesh.ndim:
            raise ValueError(
                f"layers: dims {self.dims} must start >= 1 and end at mesh.ndim={self.mesh.ndim}"
            )
        if self.n_actions < 1:
            raise ValueError("layers: n_actions must be >= 1")

    @property
    def n_layers(self) -> int:
        return len(self.dims)

    @property
    def meshes(self) -> tuple[Mesh, ...]:
        return tuple(self.mesh.prefix(d) for d in self.dims)

    @property
    def sizes(self) -> tuple[int, ...]:
        return tuple(m.size for m in self.meshes)


class LearnerParams(NamedTuple):
    """Traced learner parameters; every field is an array so a batch of learners is a vmap.

    alpha: float32 [K]  learning rate of each layer (eqs. 4, 5)
    lam:   float32 [K]  weight of each layer in the total value
    epsilon: float32 [] exploration rate of epsilon-greedy
    gamma: float32 []   discount
    bias:  float32 []   optimistic bias b added to every total value
    """

    alpha: jnp.ndarray
    lam: jnp.ndarray
    epsilon: jnp.ndarray
    gamma: jnp.ndarray
    bias: jnp.ndarray


def learner_names(n_layers: int) -> tuple[str, ...]:
    """``sarsa1`` .. ``sarsaK`` (one layer each), ``proposed`` (all layers) and, for K = 3,
    ``proposed2`` (layers 1 and 2; SPEC §2.1)."""
    extra = ("proposed2",) if n_layers == 3 else ()
    return tuple(f"sarsa{k + 1}" for k in range(n_layers)) + ("proposed",) + extra


def layer_mask(name: str, n_layers: int) -> tuple[float, ...]:
    """Which layers learner ``name`` uses (1.0) of K: ``sarsaK`` layer K alone, ``proposed`` all,
    ``proposedJ`` the first J."""
    if name == "proposed":
        return (1.0,) * n_layers
    if name.startswith("proposed"):
        j = int(name[8:])
        return tuple(1.0 if k < j else 0.0 for k in range(n_layers))
    k = int(name[5:]) - 1
    return tuple(1.0 if i == k else 0.0 for i in range(n_layers))


def presets(
    n_layers: int,
    alpha,
    lam,
    epsilon: float,
    gamma: float,
    bias: float,
) -> dict[str, LearnerParams]:
    """The paper's systems as parameter sets of the one K-layer learner.

    ``alpha`` and ``lam`` are per-layer sequences (length K). ``sarsaK`` keeps only layer K's
    ``alpha`` and ``lam`` (the others are 0, so their tables stay zero and contribute nothing);
    ``proposed`` keeps all; ``proposed2`` (K = 3) keeps layers 1 and 2.
    """
    alpha = jnp.asarray(alpha, jnp.float32).reshape(n_layers)
    lam = jnp.asarray(lam, jnp.float32).reshape(n_layers)
    out = {}
    for name in learner_names(n_layers):
        mask = jnp.asarray(layer_mask(name, n_layers), jnp.float32)
        out[name] = LearnerParams(
            alpha=alpha * mask,
            lam=lam * mask,
            epsilon=jnp.float32(epsilon),
            gamma=jnp.float32(gamma),
            bias=jnp.float32(bias),
        )
    return out


def init(layers: Layers) -> Tables:
    """All tables start at zero (paper §III.A)."""
    return tuple(jnp.zeros((n, layers.n_actions), jnp.float32) for n in layers.sizes)


def layer_cells(layers: Layers, obs: jnp.ndarray) -> jnp.ndarray:
    """Cell index of ``obs`` in every layer: int32 [K]."""
    return jnp.stack([cell_index(m, obs) for m in layers.meshes])


def layer_rows(tables: Tables, cells: jnp.ndarray) -> jnp.ndarray:
    """Each layer's action values at its cell: float32 [K, n_actions]."""
    return jnp.stack([t[cells[k]] for k, t in enumerate(tables)])


def total_value(rows: jnp.ndarray, params: LearnerParams) -> jnp.ndarray:
    """``Q = sum_k lam_k * Q_k + b`` from per-layer values ``rows[K, ...]`` (an array, or a
    sequence of K arrays: the fused kernel passes one vector of runs per layer).

    The sum runs layer by layer in a fixed order so that the same values give the same float
    whichever code path computes them.
    """
    q = params.lam[0] * rows[0]
    for k in range(1, len(rows)):
        q = q + params.lam[k] * rows[k]
    return q + params.bias


def q_values(tables: Tables, cells: jnp.ndarray, params: LearnerParams) -> jnp.ndarray:
    """Total action values ``Q(s, .)`` at layer cells ``cells``: float32 [n_actions]."""
    return total_value(layer_rows(tables, cells), params)


def act(u: jnp.ndarray, q: jnp.ndarray, epsilon: jnp.ndarray) -> jnp.ndarray:
    """Epsilon-greedy action with uniform random tie-breaking, from one uniform ``u`` in [0, 1).

    With probability epsilon (``u < epsilon``) the action is uniform over all actions, otherwise
    uniform over the greedy set ``argmax Q``. The one uniform is reused: given ``u < eps``,
    ``u / eps`` is again uniform on [0, 1), and given ``u >= eps``, ``(u - eps) / (1 - eps)`` is.
    The chosen candidate is the ``floor(v * m)``-th of the ``m`` candidates in index order.

    ``q`` is float32 ``[..., n_actions]``; :func:`act_columns` is the same rule over a sequence
    of per-action values (the form the fused GPU kernel uses, one vector of runs per action).
    """
    return act_columns(u, [q[..., a] for a in range(q.shape[-1])], epsilon)


def act_columns(u: jnp.ndarray, q_columns, epsilon: jnp.ndarray) -> jnp.ndarray:
    """:func:`act` with the action values given as a sequence ``q_columns[a]`` of arrays."""
    explore = u < epsilon
    v = jnp.where(
        explore,
        u / jnp.maximum(epsilon, 1e-30),
        (u - epsilon) / jnp.maximum(1.0 - epsilon, 1e-30),
    )
    best = q_columns[0]
    for q in q_columns[1:]:
        best = jnp.maximum(best, q)
    candidates = [explore | (q == best) for q in q_columns]
    m = candidates[0].astype(jnp.int32)
    for c in candidates[1:]:
        m = m + c.astype(jnp.int32)
    j = jnp.minimum(jnp.floor(v * m.astype(jnp.float32)).astype(jnp.int32), m - 1)
    # the j-th candidate in index order: count candidates before each action
    action = jnp.zeros_like(m)
    seen = jnp.zeros_like(m)
    for a, c in enumerate(candidates):
        action = jnp.where(c & (seen == j), jnp.int32(a), action)
        seen = seen + c.astype(jnp.int32)
    return action


def td_error(q_sa, reward, q_next, terminal, gamma):
    """SARSA TD error ``r + gamma * Q(s', a') - Q(s, a)``; ``r - Q(s, a)`` if terminal."""
    target = jnp.where(terminal, reward, reward + gamma * q_next)
    return target - q_sa


def add(tables: Tables, cells: jnp.ndarray, action: jnp.ndarray, inc: jnp.ndarray) -> Tables:
    """``Q_k[s_k, a] += inc_k`` for every layer k."""
    return tuple(t.at[cells[k], action].add(inc[k]) for k, t in enumerate(tables))


def update(
    tables: Tables, cells: jnp.ndarray, action: jnp.ndarray, delta, params: LearnerParams
) -> Tables:
    """Eqs. 4-5: ``Q_k[s_k, a] += alpha_k * delta`` for every layer k, one shared TD error."""
    return add(tables, cells, action, params.alpha * delta)
