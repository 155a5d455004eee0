"""The competitive K-layer learner of the paper (§II, eqs. 4-5) and its SARSA baselines.

A learner owns K Q-tables over nested meshes: layer 1 sees the first ``layer_dims[0]``
observation dimensions, layer k the first ``layer_dims[k-1]`` (each layer adds dimensions to the
one before). The total value used for action choice *and* the TD target is

    Q(s, a) = sum_k lam_k * Q_k[s_k, a] + b                                   (paper §III.A)

and one shared on-policy TD error ``delta = r + gamma * Q(s', a') - Q(s, a)`` (``r - Q(s, a)`` at a
terminal transition) updates every layer, ``Q_k[s_k, a] += alpha_k * delta`` (eqs. 4, 5).

The paper's three systems are presets of that one learner (:func:`presets`): ``sarsak`` has
``alpha = lam = 0`` on every layer but layer k, and ``proposed`` uses all layers (with K = 3,
``proposed2`` uses layers 1 and 2, docs/spec.md §2.1). Because an inactive table stays exactly zero,
``proposed`` with ``alpha_2 = 0`` computes bit for bit what ``sarsa1`` computes.

Everything here is a single-run pure function; the trainer (:mod:`jaxattn.trainer.train`)
vmaps them. :func:`first_action` and :func:`transition` are the trainer's per-run step as two
calls, for a task of one's own stepped in one's own loop (README, "The library").
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxattn.core import checks
from jaxattn.core.defaults import ALPHA, BIAS, EPSILON, GAMMA, LAM
from jaxattn.core.mesh import StateMesh, cell_index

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

    mesh: StateMesh
    dims: tuple[int, ...]
    n_actions: int

    def __post_init__(self):
        try:  # a list (or any sequence of whole numbers) is taken as the tuple it means
            dims = tuple(int(d) for d in self.dims)
        except (TypeError, ValueError):
            raise ValueError(f"layers: dims {self.dims!r} must be a sequence of integers") from None
        if any(d != d0 for d, d0 in zip(dims, self.dims, strict=True)):
            raise ValueError(f"layers: dims {self.dims!r} must be a sequence of integers")
        object.__setattr__(self, "dims", dims)
        if not self.dims or any(b <= a for a, b in zip(self.dims, self.dims[1:], strict=False)):
            raise ValueError(f"layers: dims {self.dims} must be non-empty and strictly increasing")
        if self.dims[0] < 1 or self.dims[-1] != self.mesh.ndim:
            raise ValueError(
                f"layers: dims {self.dims} must start >= 1 and end at mesh.ndim={self.mesh.ndim}"
            )
        if self.n_actions < 1:
            raise ValueError("layers: n_actions must be >= 1")

    @classmethod
    def of(cls, task) -> Layers:
        """A task's layers: its ``mesh``, ``layer_dims`` and ``n_actions`` (the task protocol,
        :class:`jaxattn.trainer.protocol.Task`)."""
        return cls(task.mesh, task.layer_dims, task.n_actions)

    @property
    def n_layers(self) -> int:
        return len(self.dims)

    @property
    def meshes(self) -> tuple[StateMesh, ...]:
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
    ``proposed2`` (layers 1 and 2; docs/spec.md §2.1)."""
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


def _per_layer(name: str, value, n_layers: int) -> np.ndarray:
    v = np.asarray(value, np.float32)
    if v.ndim == 0:
        return np.full(n_layers, v, np.float32)
    if v.shape != (n_layers,):
        raise ValueError(
            f"presets: {name} must be one value for every layer or {n_layers} values (one per "
            f"layer), got shape {v.shape}"
        )
    return v


def presets(
    n_layers: int = 2,
    alpha=ALPHA,
    lam=LAM,
    epsilon: float = EPSILON,
    gamma: float = GAMMA,
    bias: float = BIAS,
    *,
    numpy: bool = False,
) -> dict[str, LearnerParams]:
    """The paper's systems as parameter sets of the one K-layer learner, name ->
    :class:`LearnerParams`: JAX arrays, or with ``numpy=True`` NumPy float32 arrays.

    ``presets()`` gives the paper's two-layer system with its values (docs/spec.md §1).
    ``alpha`` and ``lam`` are one value for every layer, or a sequence of K values. Every value
    keeps the rule of its ``learner`` field (:data:`jaxattn.core.checks.LEARNER`).
    ``sarsaK`` keeps only layer K's ``alpha`` and ``lam`` (the others are 0, so their tables
    stay zero and contribute nothing); ``proposed`` keeps all; ``proposed2`` (K = 3) keeps
    layers 1 and 2. :func:`jaxattn.trainer.train.train` takes the mapping as it is. Jitted code
    takes either kind of array; the trainer builds from the NumPy ones, since even ``jnp.asarray``
    compiles a small program for each dtype and shape before the trainer compiles anything.
    """
    if isinstance(n_layers, bool) or not isinstance(n_layers, int | np.integer) or n_layers < 1:
        raise ValueError(f"presets: n_layers must be an integer >= 1, got {n_layers!r}")
    for name, v in (("epsilon", epsilon), ("gamma", gamma), ("bias", bias)):
        if np.ndim(v) != 0:
            raise ValueError(f"presets: {name} must be one number, got shape {np.shape(v)}")
    values = {"alpha": alpha, "lam": lam, "epsilon": epsilon, "gamma": gamma, "bias": bias}
    for name, v in values.items():  # the rules of the command's learner fields
        if not isinstance(v, jax.core.Tracer):
            for x in np.asarray(v, np.float64).ravel().tolist():
                checks.LEARNER[name].check(f"learner.{name}", x)
    alpha = _per_layer("alpha", alpha, n_layers)
    lam = _per_layer("lam", lam, n_layers)
    out = {}
    for name in learner_names(n_layers):
        mask = np.asarray(layer_mask(name, n_layers), np.float32)
        values = LearnerParams(
            alpha=alpha * mask,
            lam=lam * mask,
            epsilon=np.float32(epsilon),
            gamma=np.float32(gamma),
            bias=np.float32(bias),
        )
        out[name] = values if numpy else jax.tree.map(jnp.asarray, values)
    return out


def stack_learners(learners: dict[str, LearnerParams]) -> LearnerParams:
    """Stack named learner params along a leading L axis (in dict order): the ``lparams`` of
    one sweep value for :func:`jaxattn.trainer.train.train` (``jax.tree.map(lambda x: x[None],
    ...)``
    adds the sweep axis). NumPy leaves (``presets(..., numpy=True)``) stack with NumPy, on the host;
    any other with ``jnp.stack``."""

    def stack(*xs):
        if all(isinstance(x, np.ndarray | np.generic) for x in xs):
            return np.stack(xs)
        return jnp.stack(xs)

    return jax.tree.map(stack, *learners.values())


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
    """Total action values ``Q(s, .)`` at layer cells ``cells``: float32 [n_actions].

    ``tables`` is the tuple of K tables ``[cells_k, n_actions]`` (:func:`init`), ``cells`` the
    int [K] of :func:`layer_cells`, ``params.alpha`` and ``params.lam`` hold K values; other
    shapes are refused (for a batch, ``jax.vmap`` this function).
    """
    tables = tuple(tables)
    k = len(tables)
    cells = jnp.asarray(cells)
    if k == 0 or any(jnp.ndim(t) != 2 for t in tables):
        shapes = [jnp.shape(t) for t in tables]
        raise ValueError(
            f"q_values: tables must be K >= 1 arrays [cells_k, n_actions], got {shapes}"
        )
    if len({jnp.shape(t)[1] for t in tables}) != 1:
        shapes = [jnp.shape(t) for t in tables]
        raise ValueError(f"q_values: tables {shapes} must share one n_actions (last axis)")
    if cells.shape != (k,) or not jnp.issubdtype(cells.dtype, jnp.integer):
        raise ValueError(
            f"q_values: cells must be int [{k}] (one cell per layer, from layer_cells), "
            f"got {cells.dtype} {cells.shape}"
        )
    for name in ("alpha", "lam"):
        if jnp.shape(getattr(params, name)) != (k,):
            raise ValueError(
                f"q_values: params.{name} must hold {k} values (one per layer), "
                f"got shape {jnp.shape(getattr(params, name))}"
            )
    return total_value(layer_rows(tables, cells), params)


def act(u: jnp.ndarray, q: jnp.ndarray, epsilon: jnp.ndarray) -> jnp.ndarray:
    """Epsilon-greedy action with uniform random tie-breaking, from one uniform ``u`` in [0, 1).

    With probability epsilon (``u < epsilon``) the action is uniform over all actions, otherwise
    uniform over the greedy set ``argmax Q``. The one uniform is reused: given ``u < eps``,
    ``u / eps`` is again uniform on [0, 1), and given ``u >= eps``, ``(u - eps) / (1 - eps)`` is.
    The chosen candidate is the ``floor(v * m)``-th of the ``m`` candidates in index order.

    ``q`` is float32 ``[..., n_actions]``; :func:`act_columns` is the same rule over a sequence
    of per-action values (the form the fused GPU kernel uses, one vector of runs per action).

    ``u`` is a float uniform (``jax.random.uniform(key, q.shape[:-1])``), one per decision:
    a PRNG key (typed, or a raw uint32 key), an integer array, or a shape that does not broadcast
    to ``q.shape[:-1]`` is refused with a ``TypeError`` / ``ValueError``.
    """
    _check_uniform(u, q)
    return act_columns(u, [q[..., a] for a in range(q.shape[-1])], epsilon)


def _check_uniform(u, q) -> None:
    """Refuse what is not a float uniform of ``q``'s batch shape (a key, most often)."""
    u_dtype = getattr(u, "dtype", None)
    if u_dtype is not None and jnp.issubdtype(u_dtype, jax.dtypes.prng_key):
        raise TypeError(
            "act: u must be a float uniform in [0, 1), not a PRNG key; "
            "draw it with jax.random.uniform(key, q.shape[:-1])"
        )
    if u_dtype is None:  # a Python number
        u_dtype = jnp.result_type(u)
    if not jnp.issubdtype(u_dtype, jnp.floating):
        kind = " (a raw PRNG key?)" if jnp.shape(u)[-1:] == (2,) and u_dtype == jnp.uint32 else ""
        raise TypeError(
            f"act: u must be a float uniform in [0, 1), got {u_dtype}{kind}; "
            "draw it with jax.random.uniform(key, q.shape[:-1])"
        )
    batch = jnp.shape(q)[:-1]
    try:
        ok = jnp.broadcast_shapes(jnp.shape(u), batch) == batch
    except ValueError:
        ok = False
    if not ok:
        raise ValueError(
            f"act: u of shape {jnp.shape(u)} must broadcast to q's batch shape {batch} "
            f"(q is [..., n_actions] = {jnp.shape(q)})"
        )


def act_columns(u: jnp.ndarray, q_columns, epsilon: jnp.ndarray) -> jnp.ndarray:
    """:func:`act` with the action values given as a sequence ``q_columns[a]`` of arrays."""
    explore = u < epsilon
    # u / eps or (u - eps) / (1 - eps) as one division of the chosen operands (the same bits;
    # the fused GPU kernel's step then holds one division instead of two)
    v = jnp.where(explore, u, u - epsilon) / jnp.where(
        explore, jnp.maximum(epsilon, 1e-30), jnp.maximum(1.0 - epsilon, 1e-30)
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


# -- one transition at a time, for a user's own task ---------------------------------------------


class Transition(NamedTuple):
    """What :func:`transition` returns (one run; ``jax.vmap`` it for many).

    tables: the K tables after the update (eqs. 4-5), each float32 [cells_k, n_actions]
    cells:  int32 [K]  the next observation's cell in every layer
    action: int32 []   the epsilon-greedy action chosen there: the one to take next
    delta:  float32 [] the TD error of the transition
    """

    tables: Tables
    cells: jnp.ndarray
    action: jnp.ndarray
    delta: jnp.ndarray


def first_action(
    layers: Layers, tables: Tables, params: LearnerParams, obs: jnp.ndarray, u: jnp.ndarray
) -> tuple[jnp.ndarray, jnp.ndarray]:
    """The first decision of a run: ``(cells int32 [K], action int32 [])`` of observation
    ``obs`` [mesh.ndim], with one uniform ``u`` for :func:`act`."""
    cells = layer_cells(layers, obs)
    return cells, act(u, q_values(tables, cells, params), params.epsilon)


def transition(
    layers: Layers,
    tables: Tables,
    params: LearnerParams,
    cells: jnp.ndarray,
    action: jnp.ndarray,
    reward: jnp.ndarray,
    next_obs: jnp.ndarray,
    terminal: jnp.ndarray,
    u: jnp.ndarray,
) -> Transition:
    """One on-policy SARSA transition ``(s, a, r, s', a')`` of the K-layer learner, the step the
    trainer takes for every run (paper §II; eqs. 4-5):

    1. observe: the cells ``s'_k`` of ``next_obs`` in every layer (:func:`layer_cells`);
    2. act: ``a'`` epsilon-greedy on ``Q(s', .) = sum_k lam_k Q_k[s'_k, .] + b`` (:func:`act`,
       with the one uniform ``u`` in [0, 1));
    3. TD error: ``delta = r + gamma * Q(s', a') - Q(s, a)``, or ``r - Q(s, a)`` if ``terminal``;
    4. update: ``Q_k[s_k, a] += alpha_k * delta`` for every layer (eq. 4 for layer 1, eq. 5 for
       layer 2, one shared delta).

    ``cells`` and ``action`` are ``s`` and ``a``: those :func:`first_action` or the previous
    transition returned. Both values and ``a'`` are read from the tables before this update, as
    in the trainer. With a gymnax-style task that resets itself when an episode ends,
    ``next_obs`` of a terminal step is the next episode's first observation: ``a'`` is then that
    episode's first action, and the TD error ignores it.
    """
    q_sa = q_values(tables, cells, params)[action]
    next_cells, next_action = first_action(layers, tables, params, next_obs, u)
    q_next = q_values(tables, next_cells, params)[next_action]
    delta = td_error(q_sa, reward, q_next, terminal, params.gamma)
    return Transition(update(tables, cells, action, delta, params), next_cells, next_action, delta)
