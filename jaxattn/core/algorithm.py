"""The trainer's per-step algorithm, written once for both ways of running a chunk.

One decision step of every run of a batch, as pure array code over a *vector of runs* (every
array below has the runs on its leading axis; a layer's or an action's values are a tuple of
such vectors, the form both the XLA path and the fused kernel compute in):

  1. observe: the layer cells ``s_k`` of every learner run;
  2. act: ``a`` epsilon-greedy on ``Q(s, .) = sum_k lam_k Q_k[s_k, .] + b`` (:func:`choose`);
  3. the pending transition ``(s, a, r)`` of the step before gets its TD update now that
     ``Q(s', a')`` is known (:func:`td_increment`, eqs. 4-5 of the paper);
  4. the task steps; the new transition becomes the pending one (:func:`next_pending`);
  5. success and return are recorded, and a run whose episode ended stops.

At the end of a trial the last pending transition is terminal (done or time limit) and takes
its update with target ``r`` (:func:`finish`). Each of these rules exists only here.

What the two chunk paths do differently is an :class:`Access`, handed in by the path:

  * how a table row is read and an increment written (``read``, ``write``): a gather and a
    scatter-add on arrays in XLA (:mod:`jaxattn.trainer.chunk_xla`); pointer loads and masked stores
    in the kernel (:mod:`jaxattn.trainer.chunk_pallas`), which stores ``value + increment`` from the
    value it carries, since its tables are not arrays it can add to;
  * ``rounded``: the kernel keeps each increment out of FMA contraction (Triton contracts
    ``v + alpha * delta`` into one FMA, XLA's scatter-add rounds the product on its own), so
    that both paths round alike; XLA needs nothing;
  * how runs lie in the batch and the task is called: XLA vmaps the single-run task over its
    runs and keeps the learners and the references that act without learning in separate
    sub-batches (``learners``, ``actions``), so the learner arithmetic covers the learners
    alone; in the kernel every lane is one run with a role, the task's functions are called
    on lane vectors directly, and a reference lane's action replaces the learner's by a
    select. The cells come from ``observe`` in XLA and from ``features`` in the kernel
    (Triton has no small non-power-of-two axes to stack an observation in);
  * how draws arrive: the path's loop hands each step its uniforms and task noise (scanned
    over in XLA, loaded a step ahead in the kernel), so the loops over steps and trials are
    the paths' own.

Actions that last several steps (a task with ``decides``) are the same algorithm with one
more rule: where a run does not decide, it keeps its action, takes no TD update, and the
pending transition sums its rewards (one semi-Markov step: gamma applies once per decision).
Only the XLA path runs such tasks.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from jaxattn.core import learners as L


class Pending(NamedTuple):
    """The transition of every learner run waiting for its TD update (leaves ``[R]``).

    has:    bool    a transition is pending
    term:   bool    it ended the episode (its target is ``r``)
    cells:  tuple of K int32: its cell in every layer
    action: int32
    reward: float32 (summed over the steps of an action that lasts several)
    vals:   tuple of K float32: each layer's current table value at (cell, action)
    """

    has: Any
    term: Any
    cells: tuple
    action: Any
    reward: Any
    vals: tuple


def no_pending(n_layers: int, shape: tuple[int, ...]) -> Pending:
    """Nothing pending, for runs of ``shape``."""
    false = jnp.zeros(shape, jnp.bool_)
    zeros_i, zeros_f = jnp.zeros(shape, jnp.int32), jnp.zeros(shape, jnp.float32)
    return Pending(false, false, (zeros_i,) * n_layers, zeros_i, zeros_f, (zeros_f,) * n_layers)


class Access(NamedTuple):
    """What a chunk path supplies to :func:`step` and :func:`finish` (see the module docstring).

    R runs step; RL of them are learners (in the kernel R = RL, every lane).

    cells(state) -> tuple of K int32 [RL]: the learner runs' cells in every layer.
    read(tables, cells) -> rows, rows[k][a] float32 [RL]: each layer's values at its cell.
    write(tables, pend, inc, mask) -> tables: ``Q_k[pend.cells_k, pend.action] += inc_k``
      where ``mask`` (bool [RL]; ``inc`` is 0 elsewhere).
    rounded(x) -> x: an increment as it is added to a table (identity, or kept out of FMAs).
    learners(x) -> the learner runs' part of an all-runs array.
    actions(a, state, running, dec) -> (every run's action [R], running): the learners'
      actions ``a`` [RL] with the references' added.
    task_step(state, action, noise) -> (state, reward float32 [R], done bool [R],
      success bool [R]) of every run.
    decides(state) -> bool [R], or None: the task's ``decides`` (None: every step decides).
    """

    cells: Callable
    read: Callable
    write: Callable
    rounded: Callable
    learners: Callable
    actions: Callable
    task_step: Callable
    decides: Callable | None = None


class Carry(NamedTuple):
    """The state of a trial between steps.

    tables:    the path's tables (XLA: the arrays; the kernel: None, it writes in place)
    state:     the task state of every run, leaves [R, ...]
    alive:     bool [R], the episode goes on
    succ:      bool [R], the episode has succeeded
    nonfinite: float32 [RL], the sum of every increment times 0: 0 while all are finite
    ret:       float32 [R], the sum of the rewards
    pend:      :class:`Pending` of the learner runs
    running:   the references' running actions (semi-Markov tasks; the path's own layout)
    """

    tables: Any
    state: Any
    alive: Any
    succ: Any
    nonfinite: Any
    ret: Any
    pend: Pending
    running: Any


def start(tables, state, n_runs: int, n_learners: int, n_layers: int, running=None) -> Carry:
    """The carry of a trial's first step: every run alive, nothing pending."""
    return Carry(
        tables=tables,
        state=state,
        alive=jnp.ones(n_runs, jnp.bool_),
        succ=jnp.zeros(n_runs, jnp.bool_),
        nonfinite=jnp.zeros(n_learners, jnp.float32),
        ret=jnp.zeros(n_runs, jnp.float32),
        pend=no_pending(n_layers, (n_learners,)),
        running=running,
    )


def choose(rows, u, lp: L.LearnerParams):
    """Epsilon-greedy action on the total value ``sum_k lam_k Q_k[s_k, a] + b`` (paper §III.A)
    of every run: ``rows[k][a]`` float32 [RL], ``u`` float32 [RL] -> int32 [RL]."""
    n_actions = len(rows[0])
    q = [L.total_value([r[a] for r in rows], lp) for a in range(n_actions)]
    return L.act_columns(u, q, lp.epsilon)


def chosen_values(rows, action) -> tuple:
    """Each layer's value at the chosen action, ``rows[k][action]``: tuple of K [RL]."""
    vals = []
    for r in rows:
        v = r[0]
        for b in range(1, len(r)):
            v = jnp.where(action == b, r[b], v)
        vals.append(v)
    return tuple(vals)


def td_increment(lp: L.LearnerParams, pend: Pending, q_next, update, rounded) -> tuple:
    """The pending transition's update of every layer, eqs. 4-5 with one shared TD error:
    ``inc_k = alpha_k * delta`` with ``delta = r + gamma * Q(s', a') - Q(s, a)`` (``r - Q(s, a)``
    if terminal), 0 where ``update`` is False. ``Q(s, a)`` is the total of ``pend.vals``;
    ``q_next`` is ``Q(s', a')``. Returns a tuple of K float32 [RL], each ``rounded``."""
    delta = L.td_error(L.total_value(pend.vals, lp), pend.reward, q_next, pend.term, lp.gamma)
    delta = jnp.where(update, delta, 0.0)
    return tuple(rounded(alpha * delta) for alpha in lp.alpha)


def count_nonfinite(nonfinite, inc):
    """Add ``x * 0`` of every increment: 0 for a finite x, NaN otherwise (one FMA a layer in the
    kernel, where ``isfinite`` costs bit tests)."""
    for x in inc:
        nonfinite = nonfinite + x * 0.0
    return nonfinite


def next_pending(pend: Pending, new: Pending, inc, dec=None) -> Pending:
    """The pending transition after a step: ``new``, the step's own ``(s, a, r)`` with
    ``new.vals`` read before this step's update; where that update ``inc`` hit the same
    (cell, action), it is added, as if the tables were read again.

    With ``dec`` (semi-Markov tasks), a run that did not decide keeps its pending transition and
    adds the step's reward to it (``new.has``: the run took the step)."""
    vals = tuple(
        jnp.where((c == pc) & (new.action == pend.action) & pend.has, v + i, v)
        for c, pc, v, i in zip(new.cells, pend.cells, new.vals, inc, strict=True)
    )
    fresh = new._replace(vals=vals)
    if dec is None:
        return fresh
    going = pend._replace(
        term=jnp.where(new.has, new.term, pend.term),
        reward=pend.reward + jnp.where(new.has, new.reward, 0.0),
    )
    return jax.tree.map(lambda x, y: jnp.where(dec, x, y), fresh, going)


def _runs(c, x):
    """``c`` [R] shaped to select whole runs of ``x`` [R, ...]."""
    return c.reshape(c.shape + (1,) * (jnp.ndim(x) - c.ndim))


def step(access: Access, lp: L.LearnerParams, valid, carry: Carry, u, noise) -> Carry:
    """One decision step of every run (the module docstring's 1-5).

    ``lp`` holds each learner run's parameters (``alpha``, ``lam`` as tuples of K [RL]);
    ``valid`` (bool) is False in trials past the run's end, which update nothing; ``u`` the
    learners' choice uniforms float32 [RL]; ``noise`` the task's step noise of every run."""
    tables, state, alive, succ, nonfinite, ret, pend, running = carry
    cells = access.cells(state)
    rows = access.read(tables, cells)
    # an ended episode decides at once: its terminal update is due
    dec = None if access.decides is None else access.decides(state) | ~alive
    dec_l = None if dec is None else access.learners(dec)
    a = choose(rows, u, lp)
    update = pend.has & valid
    if dec_l is not None:
        a = jnp.where(dec_l, a, pend.action)
        update = update & dec_l
    vals = chosen_values(rows, a)
    inc = td_increment(lp, pend, L.total_value(vals, lp), update, access.rounded)
    tables = access.write(tables, pend, inc, update)
    nonfinite = count_nonfinite(nonfinite, inc)
    a_all, running = access.actions(a, state, running, dec)
    new_state, r, done, success = access.task_step(state, a_all, noise)
    state = jax.tree.map(lambda x, y: jnp.where(_runs(alive, x), x, y), new_state, state)
    learners = access.learners
    new = Pending(learners(alive), learners(done), tuple(cells), a, learners(r), vals)
    pend = next_pending(pend, new, inc, dec_l)
    ret = ret + jnp.where(alive, r, 0.0)
    succ = succ | (alive & success)
    return Carry(tables, state, alive & ~done, succ, nonfinite, ret, pend, running)


def finish(access: Access, lp: L.LearnerParams, valid, carry: Carry):
    """The end of a trial: the last pending transition is terminal (done or time limit), its
    target ``r``. Returns ``(tables, finite)``, ``finite`` bool [RL]: every increment of the
    trial was finite."""
    pend = carry.pend._replace(term=jnp.ones_like(carry.pend.term))
    update = pend.has & valid
    inc = td_increment(lp, pend, jnp.zeros_like(pend.reward), update, access.rounded)
    tables = access.write(carry.tables, pend, inc, update)
    return tables, count_nonfinite(carry.nonfinite, inc) == 0.0
