"""The XLA way of running a chunk: every run's trials as vmapped single-run code.

Layout of a training batch: ``W`` sweep values x ``S`` sets x ``L`` learners, plus ``P`` reference
policies per set that act without learning, flattened set-major into ``N = S*W*(L+P)`` runs.
:class:`XlaChunk` builds the function that advances all of them by ``chunk`` trials; the
driver (:mod:`jaxattn.train`) calls it between snapshots. Random numbers: :mod:`jaxattn.draws`.

The task protocol (see :mod:`jaxattn.tasks.capture`): ``n_actions``, ``max_steps``,
``draw_trial(key, params) -> (reset_noise, step_noise[max_steps])``, ``reset_from_noise``,
``step_from_noise(state, action, noise_k, params) -> (state, reward, done, success)``,
``observe(state, params) -> obs`` and ``references``: name -> policy(state, params).
An episode ends when ``done`` or after ``max_steps`` steps (time limit, treated as terminal).

Actions that last several steps (the guiding task's primitives, stepped one segment at a time
so that no run waits for another's longer primitive) are an optional method
``decides(state, params) -> bool``: where it is False the run takes no decision and no TD
update; its running action is passed to ``step_from_noise`` again and the rewards add up into
the pending transition, which is updated at the next decision (one semi-Markov step: the
rewards of one action are summed undiscounted, gamma applies once per decision). A choice
uniform is drawn for every step and used only where the run decides.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from jaxattn import learners as L
from jaxattn.draws import trial_draws
from jaxattn.learners import Layers, LearnerParams


class Pending(NamedTuple):
    """The transition waiting for its TD update (one learner, one run).

    has:   bool []     a transition is pending
    term:  bool []     it ended the episode (target = r)
    cells: int32 [K]   its layer cells
    action: int32 []
    reward: float32 []
    vals:  float32 [K] each layer's current table value at (cell, action)
    """

    has: jnp.ndarray
    term: jnp.ndarray
    cells: jnp.ndarray
    action: jnp.ndarray
    reward: jnp.ndarray
    vals: jnp.ndarray


def _no_pending(n_layers: int) -> Pending:
    return Pending(
        has=jnp.bool_(False),
        term=jnp.bool_(False),
        cells=jnp.zeros(n_layers, jnp.int32),
        action=jnp.int32(0),
        reward=jnp.float32(0.0),
        vals=jnp.zeros(n_layers, jnp.float32),
    )


def _where(c, a, b):
    return jax.tree.map(lambda x, y: jnp.where(c, x, y), a, b)


@dataclass(frozen=True)
class XlaChunk:
    """A chunk of trials of every run as XLA code: the single-run task and learner, vmapped
    over the flat run axis, in a ``lax.scan`` over steps inside a ``lax.scan`` over trials.

    Memory layout (measured, see PERFORMANCE.md): the tables of all runs of a layer live in one
    2-D array ``[runs, cells_k * n_actions]``, and each step does one gather of R rows and one
    scatter of R values per layer. Everything else is the single-run code of the task and the
    learner, vmapped over the flat run axis. A vmapped per-run ``.at[].add`` compiles to a 5-index
    scatter that ran at half the speed on the 2-core CPU.
    """

    task: Any
    layers: Layers
    chunk: int
    record_returns: bool = False  # also output each trial's return (sum of its rewards)

    @property
    def reference_names(self) -> tuple[str, ...]:
        return tuple(self.task.references)

    def _trial(self, tables, set_keys, trial, valid, lparams: LearnerParams, tparams):
        """One trial of every run. Shapes: set_keys [S]; lparams leaves [S, W, R, ...] with R =
        L learners then P references; tparams leaves [W]; tables layer k [S*W*R, cells_k*A].

        A reference is a run that never learns (its alpha is 0) and whose action comes from its
        fixed policy instead of the tables; batching it with the learners keeps the sequential
        loop as short as one learner's.
        """
        task, layers = self.task, self.layers
        n_actions = layers.n_actions
        refs = tuple(task.references.values())
        n_sets, n_sweep, n_runs = lparams.epsilon.shape
        n_learners = n_runs - len(refs)
        swr = (n_sets, n_sweep, n_runs)

        def per_run(x, axes):  # put x's axes at `axes` of (S, W, R), broadcast, flatten
            x = jnp.expand_dims(x, [i for i in range(3) if i not in axes])
            return jnp.broadcast_to(x, swr + x.shape[3:]).reshape((-1,) + x.shape[3:])

        # Randomness, drawn in bulk once per trial.
        reset_noise, step_noise, uniforms = trial_draws(task, set_keys, trial, tparams, n_learners)
        uniforms = jnp.concatenate([uniforms, jnp.zeros((n_sets, len(refs), task.max_steps))], 1)
        uniforms = per_run(uniforms, (0, 2))  # [N, T]
        step_noise = jax.tree.map(lambda x: per_run(x, (0, 1)), step_noise)  # [N, T, ...]
        reset_noise = jax.tree.map(lambda x: per_run(x, (0, 1)), reset_noise)
        tp_runs = jax.tree.map(lambda x: per_run(x, (1,)), tparams)
        lp_runs = jax.tree.map(lambda x: x.reshape((-1,) + x.shape[3:]), lparams)
        policy = per_run(
            jnp.concatenate(
                [jnp.zeros(n_learners, jnp.int32), jnp.arange(1, len(refs) + 1, dtype=jnp.int32)]
            ),
            (2,),
        )
        state0 = jax.vmap(task.reset_from_noise)(reset_noise, tp_runs)
        n = policy.shape[0]
        run_ids = jnp.arange(n, dtype=jnp.int32)

        # One int32 index per value (about 10 % less CPU time than a (run, column) index pair,
        # measured) while it fits; the pair beyond 2**31 values a layer.
        widths = [size * n_actions for size in layers.sizes]
        flat1d = all(n * w < 2**31 for w in widths)

        def gather(tables, cells):  # -> [N, K, A]
            cols = cells[:, :, None] * n_actions + jnp.arange(n_actions, dtype=jnp.int32)
            if flat1d:
                return jnp.stack(
                    [
                        t.reshape(-1)[run_ids[:, None] * w + cols[:, k]]
                        for k, (t, w) in enumerate(zip(tables, widths, strict=True))
                    ],
                    1,
                )
            return jnp.stack([t[run_ids[:, None], cols[:, k]] for k, t in enumerate(tables)], 1)

        def scatter(tables, pend: Pending, inc):  # Q_k[s_k, a] += inc_k (eqs. 4-5)
            cols = pend.cells * n_actions + pend.action[:, None]
            if flat1d:
                return tuple(
                    t.reshape(-1).at[run_ids * w + cols[:, k]].add(inc[:, k]).reshape(t.shape)
                    for k, (t, w) in enumerate(zip(tables, widths, strict=True))
                )
            return tuple(t.at[run_ids, cols[:, k]].add(inc[:, k]) for k, t in enumerate(tables))

        # A task with ``decides`` (actions that last several steps) acts only where it decides;
        # elsewhere the running action goes on and the pending transition collects the rewards.
        # Tasks without it decide at every step, and compile to the same program as before.
        decides = getattr(task, "decides", None)

        def choose(rows, state, u, lp, tp, pol, pend, dec):
            a = L.act(u, L.total_value(rows, lp), lp.epsilon)
            for p, fn in enumerate(refs):
                a = jnp.where(pol == p + 1, fn(state, tp), a)
            if decides is not None:
                a = jnp.where(dec, a, pend.action)
            vals = rows[:, a]
            q_sa = L.total_value(pend.vals, lp)
            delta = L.td_error(q_sa, pend.reward, L.total_value(vals, lp), pend.term, lp.gamma)
            update = pend.has & valid if decides is None else pend.has & valid & dec
            inc = lp.alpha * jnp.where(update, delta, 0.0)
            return a, vals, inc

        def advance(state, alive, succ, a, z, tp, cells, vals, inc, pend, dec):
            same = (cells == pend.cells) & (a == pend.action) & pend.has
            vals = jnp.where(same, vals + inc, vals)  # = re-reading the updated tables
            new_state, r, done, success = task.step_from_noise(state, a, z, tp)
            state = _where(alive, new_state, state)
            fresh = Pending(has=alive, term=done, cells=cells, action=a, reward=r, vals=vals)
            if decides is not None:  # go on: the same transition, its rewards summed
                going = pend._replace(
                    term=jnp.where(alive, done, pend.term),
                    reward=pend.reward + jnp.where(alive, r, 0.0),
                )
                fresh = _where(dec, fresh, going)
            ret_r = jnp.where(alive, r, 0.0)
            return state, alive & ~done, succ | (alive & success), fresh, ret_r

        cells_of = jax.vmap(lambda s, tp: L.layer_cells(layers, task.observe(s, tp)))

        def body(carry, xs):
            tables, state, alive, succ, finite, ret, pend = carry
            u, z = xs
            cells = cells_of(state, tp_runs)
            rows = gather(tables, cells)
            # An ended episode decides at once: its terminal update is due.
            dec = None if decides is None else jax.vmap(decides)(state, tp_runs) | ~alive
            a, vals, inc = jax.vmap(choose)(rows, state, u, lp_runs, tp_runs, policy, pend, dec)
            tables = scatter(tables, pend, inc)
            finite = finite & jnp.all(jnp.isfinite(inc), axis=1)
            state, alive, succ, pend, r = jax.vmap(advance)(
                state, alive, succ, a, z, tp_runs, cells, vals, inc, pend, dec
            )
            return (tables, state, alive, succ, finite, ret + r, pend), None

        carry = (
            tables,
            state0,
            jnp.ones(n, bool),
            jnp.zeros(n, bool),
            jnp.ones(n, bool),
            jnp.zeros(n, jnp.float32),
            jax.tree.map(
                lambda x: jnp.broadcast_to(x, (n,) + x.shape), _no_pending(layers.n_layers)
            ),
        )
        xs = (uniforms.T, jax.tree.map(lambda x: jnp.moveaxis(x, 1, 0), step_noise))
        (tables, _, _, succ, finite, ret, pend), _ = jax.lax.scan(body, carry, xs)
        # The last transition is terminal (done or time limit): target = r.
        q_sa = jax.vmap(L.total_value)(pend.vals, lp_runs)
        inc = lp_runs.alpha * jnp.where(pend.has & valid, pend.reward - q_sa, 0.0)[:, None]
        tables = scatter(tables, pend, inc)
        finite = finite & jnp.all(jnp.isfinite(inc), axis=1)
        out = {"success": succ.reshape(swr), "finite": finite.reshape(swr)}
        if self.record_returns:
            out["returns"] = ret.reshape(swr)
        return tables, out

    def chunk_fn(self, tables, set_keys, trial0, n_valid, lparams, tparams):
        """Advance all runs by ``chunk`` trials (those past ``n_valid`` learn nothing).

        Returns ``(tables, per_trial)``; ``per_trial`` maps ``success`` and ``finite`` (bool) and,
        with ``record_returns``, ``returns`` (float32) to arrays [S, W, R, chunk]: each trial's
        success, whether every TD update of the run in that trial was finite, its return.
        """

        def body(tables, i):
            return self._trial(tables, set_keys, trial0 + i, i < n_valid, lparams, tparams)

        tables, out = jax.lax.scan(body, tables, jnp.arange(self.chunk, dtype=jnp.int32))
        return tables, {k: jnp.moveaxis(v, 0, -1) for k, v in out.items()}
