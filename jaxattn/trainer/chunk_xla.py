"""The XLA way of running a chunk: every run's trials as vmapped single-run code.

Layout of a training batch: ``W`` sweep values x ``S`` sets x ``L`` learners, plus ``P`` reference
policies per set that act without learning, flattened set-major into ``N = S*W*(L+P)`` runs. Only
the ``S*W*L`` learner runs have tables (``[S*W*L, cells_k * A]`` per layer, set-major).
:class:`XlaChunk` builds the function that advances all of them by ``chunk`` trials; the
driver (:mod:`jaxattn.trainer.train`) calls it between snapshots. Random numbers:
:mod:`jaxattn.core.draws`.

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
from typing import Any

import jax
import jax.numpy as jnp

from jaxattn.core import algorithm
from jaxattn.core import learners as L
from jaxattn.core.draws import trial_draws
from jaxattn.core.learners import Layers, LearnerParams


class _Runs:
    """How the XLA path lays out a batch: ``S`` sets x ``W`` sweep values x (``L`` learners then
    ``P`` references), flattened set-major into ``N`` runs, of which the ``NL = S*W*L``
    learners have table rows; and the :class:`jaxattn.core.algorithm.Access` over that layout."""

    def __init__(self, task, layers: Layers, n_sets: int, n_sweep: int, n_learners: int):
        self.task, self.layers = task, layers
        self.n_sets, self.n_sweep, self.n_learners = n_sets, n_sweep, n_learners
        self.refs = tuple(task.references.values())
        self.n_refs = len(self.refs)
        self.n_runs = n_learners + self.n_refs
        self.swr = (n_sets, n_sweep, self.n_runs)
        self.n = n_sets * n_sweep * self.n_runs
        self.n_l = n_sets * n_sweep * n_learners
        # One int32 index per row (faster than a (run, column) pair: measured) while the
        # values fit; the pair beyond 2**31 values a layer.
        self.widths = [size * layers.n_actions for size in layers.sizes]
        self.flat1d = all(self.n_l * w < 2**31 for w in self.widths)
        self.run_ids = jnp.arange(self.n_l, dtype=jnp.int32)

    def per_run(self, x, axes, runs=None):
        """``x``, whose axes at ``axes`` of (S, W, runs) it has, broadcast to every run and
        flattened (``runs``: the runs per (set, sweep value), default all)."""
        runs = self.n_runs if runs is None else runs
        x = jnp.expand_dims(x, [i for i in range(3) if i not in axes])
        shape = (self.n_sets, self.n_sweep, runs) + x.shape[3:]
        flat = (self.n_sets * self.n_sweep * runs,) + x.shape[3:]
        return jnp.broadcast_to(x, shape).reshape(flat)

    def part(self, x, lo, hi):
        """The runs ``lo .. hi - 1`` of each (set, sweep value) of ``x`` [N, ...], flattened."""
        x = x.reshape(self.swr + x.shape[1:])[:, :, lo:hi]
        return x.reshape((self.n_sets * self.n_sweep * (hi - lo),) + x.shape[3:])

    def learners(self, x):
        return self.part(x, 0, self.n_learners)

    def references(self, x):
        return self.part(x, self.n_learners, self.n_runs)

    def joined(self, x_l, x_p):
        """Learner runs and reference runs -> every run, set-major."""
        s, w = self.n_sets, self.n_sweep
        x_l = x_l.reshape((s, w, self.n_learners) + x_l.shape[1:])
        x_p = x_p.reshape((s, w, self.n_refs) + x_p.shape[1:])
        x = jnp.concatenate([x_l, x_p], 2)
        return x.reshape((self.n,) + x.shape[3:])

    def read(self, tables, cells):
        """``rows[k][a]``: a gather of NL rows per layer."""
        n_actions, sizes = self.layers.n_actions, self.layers.sizes
        if self.flat1d:  # one index per run and layer, its A values a contiguous row
            rows = [
                t.reshape(-1, n_actions)[self.run_ids * size + c]
                for t, size, c in zip(tables, sizes, cells, strict=True)
            ]
        else:
            a = jnp.arange(n_actions, dtype=jnp.int32)
            rows = [
                t[self.run_ids[:, None], c[:, None] * n_actions + a]
                for t, c in zip(tables, cells, strict=True)
            ]
        return [[r[:, a] for a in range(n_actions)] for r in rows]

    def write(self, tables, pend: algorithm.Pending, inc, mask):
        """``Q_k[s_k, a] += inc_k``: a scatter-add of NL values per layer (``inc`` is 0 where
        ``mask`` is False)."""
        del mask
        n_actions, out = self.layers.n_actions, []
        for t, w, c, x in zip(tables, self.widths, pend.cells, inc, strict=True):
            col = c * n_actions + pend.action
            if self.flat1d:
                out.append(t.reshape(-1).at[self.run_ids * w + col].add(x).reshape(t.shape))
            else:
                out.append(t.at[self.run_ids, col].add(x))
        return tuple(out)

    def access(self, tp_runs) -> algorithm.Access:
        """The :class:`jaxattn.core.algorithm.Access` of this layout, with the task params
        ``tp_runs`` (leaves [N, ...]) of every run."""
        task, layers, refs = self.task, self.layers, self.refs
        tp_learners = jax.tree.map(self.learners, tp_runs)
        tp_refs = jax.tree.map(self.references, tp_runs)
        policy = self.per_run(jnp.arange(self.n_refs, dtype=jnp.int32), (2,), self.n_refs)
        decides = getattr(task, "decides", None)
        cells_of = jax.vmap(lambda s, tp: L.layer_cells(layers, task.observe(s, tp)))

        def cells(state):
            c = cells_of(jax.tree.map(self.learners, state), tp_learners)
            return tuple(c[:, k] for k in range(layers.n_layers))

        def reference(state, tp, pol, running, dec):  # one reference run
            a = refs[0](state, tp)
            for p, fn in enumerate(refs[1:], 1):
                a = jnp.where(pol == p, fn(state, tp), a)
            return a if dec is None else jnp.where(dec, a, running)

        def actions(a_l, state, running, dec):
            if not self.n_refs:
                return a_l, running
            state_p = jax.tree.map(self.references, state)
            dec_p = None if dec is None else self.references(dec)
            running = jax.vmap(reference)(state_p, tp_refs, policy, running, dec_p)
            return self.joined(a_l, running), running

        def task_step(state, a, z):
            state, r, done, success = jax.vmap(task.step_from_noise)(state, a, z, tp_runs)
            return state, r.astype(jnp.float32), done, success

        return algorithm.Access(
            cells=cells,
            read=self.read,
            write=self.write,
            rounded=lambda x: x,
            learners=self.learners,
            actions=actions,
            task_step=task_step,
            decides=None if decides is None else (lambda s: jax.vmap(decides)(s, tp_runs)),
        )


@dataclass(frozen=True)
class XlaChunk:
    """A chunk of trials of every run as XLA code: the single-run task and learner, vmapped
    over the flat run axis, in a ``lax.scan`` over steps inside a ``lax.scan`` over trials.

    Memory layout: the tables of all learner runs of a layer live in one 2-D array
    ``[runs, cells_k * n_actions]``, and each step does one gather of R rows and one scatter of
    R values per layer (a vmapped per-run ``.at[].add`` would compile to a slower 5-index
    scatter). The step itself is :func:`jaxattn.core.algorithm.step` over the layout of
    :class:`_Runs`.
    """

    task: Any
    layers: Layers
    chunk: int
    record_returns: bool = False  # also output each trial's return (sum of its rewards)

    @property
    def reference_names(self) -> tuple[str, ...]:
        return tuple(self.task.references)

    def _trial(self, tables, set_keys, trial, valid, lparams: LearnerParams, tparams):
        """One trial of every run (:func:`jaxattn.core.algorithm.step` over its steps, then
        :func:`jaxattn.core.algorithm.finish`). Shapes: set_keys [S]; lparams leaves [S, W, L, ...]
        (the learners); tparams leaves [W]; tables layer k [S*W*L, cells_k*A].

        A reference is a run that never learns: its action comes from its fixed policy, it has
        no tables and no TD update. It steps in the same batch as the learners (one task step
        over all S*W*(L+P) runs keeps the sequential loop as short as one learner's), while the
        gathers, the action choice, the TD error and the scatters cover the learners alone.
        """
        runs = _Runs(self.task, self.layers, *lparams.epsilon.shape)
        # Randomness, drawn in bulk once per trial.
        reset_noise, step_noise, uniforms = trial_draws(
            self.task, set_keys, trial, tparams, runs.n_learners
        )
        uniforms = runs.per_run(uniforms, (0, 2), runs.n_learners)  # [NL, T]
        step_noise = jax.tree.map(lambda x: runs.per_run(x, (0, 1)), step_noise)  # [N, T, ...]
        reset_noise = jax.tree.map(lambda x: runs.per_run(x, (0, 1)), reset_noise)
        tp_runs = jax.tree.map(lambda x: runs.per_run(x, (1,)), tparams)
        lp = jax.tree.map(lambda x: x.reshape((-1,) + x.shape[3:]), lparams)
        lp = lp._replace(alpha=tuple(lp.alpha.T), lam=tuple(lp.lam.T))  # K vectors of runs
        access = runs.access(tp_runs)
        state0 = jax.vmap(self.task.reset_from_noise)(reset_noise, tp_runs)
        running = jnp.zeros(runs.n - runs.n_l, jnp.int32)  # the references' running actions
        carry = algorithm.start(tables, state0, runs.n, runs.n_l, self.layers.n_layers, running)

        def body(carry, xs):
            return algorithm.step(access, lp, valid, carry, *xs), None

        xs = (uniforms.T, jax.tree.map(lambda x: jnp.moveaxis(x, 1, 0), step_noise))
        carry, _ = jax.lax.scan(body, carry, xs)
        tables, finite = algorithm.finish(access, lp, valid, carry)
        if runs.n_refs:
            finite = runs.joined(finite, jnp.ones(runs.n - runs.n_l, bool))
        out = {"success": carry.succ.reshape(runs.swr), "finite": finite.reshape(runs.swr)}
        if self.record_returns:
            out["returns"] = carry.ret.reshape(runs.swr)
        return tables, out

    def chunk_fn(self, tables, set_keys, trial0, n_valid, lparams, tparams):
        """Advance all runs by ``chunk`` trials (those past ``n_valid`` learn nothing).

        ``tables``: the learner runs' tables; ``lparams`` leaves [S, W, L, ...] (the learners:
        the references' policies come from the task). Returns ``(tables, per_trial)``;
        ``per_trial`` maps ``success`` and ``finite`` (bool) and, with ``record_returns``,
        ``returns`` (float32) to arrays [S, W, R, chunk]: each trial's success, whether every TD
        update of the run in that trial was finite, its return.
        """

        def body(tables, i):
            return self._trial(tables, set_keys, trial0 + i, i < n_valid, lparams, tparams)

        tables, out = jax.lax.scan(body, tables, jnp.arange(self.chunk, dtype=jnp.int32))
        return tables, {k: jnp.moveaxis(v, 0, -1) for k, v in out.items()}
