"""The one-call batched trainer: every set of every learner (and every sweep value) at once.

Layout of a training batch: ``W`` sweep values x ``S`` sets x ``L`` learners, plus ``P`` reference
policies per set that act without learning. One compiled *chunk* function advances all of them by
``C`` trials; :func:`train` calls it ``ceil(trials / C)`` times (so a progress bar can move and
snapshots can be taken between chunks). Chunking never changes a number: every random draw is
keyed by ``(set id, stream, trial index)`` with :func:`jax.random.fold_in`, and trials past the
end of the run inside the last chunk update nothing (their learning rates are masked to zero).

Random streams of one set (``set_key = fold_in(key(seed), set_id)``):
  * stream 0, the task: ``fold_in(fold_in(set_key, 0), trial)`` draws the trial's agent noise.
    Every learner and every reference of a set meets the *same* agent (common random numbers),
    so differences between learners are not noise between agents.
  * stream 1 + l, learner l's action choices: one uniform per decision.

A run's result depends only on its set id, learner, config and seed, never on how many runs
share the batch.

The trainer knows nothing about a task beyond this protocol (see :mod:`jaxattn.tasks.capture`):
``n_actions``, ``max_steps``, ``draw_trial(key, params) -> (reset_noise, step_noise[max_steps])``,
``reset_from_noise``, ``step_from_noise(state, action, noise_k, params) -> (state, reward, done,
success)``, ``observe(state, params) -> obs`` and ``references``: name -> policy(state, params).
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

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxattn import learners as L
from jaxattn.learners import Layers, LearnerParams

TASK_STREAM = 0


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


def task_draws(task, set_key, trial, tparams):
    """The task noise of one trial of one set (shared by all its runs)."""
    key = jax.random.fold_in(jax.random.fold_in(set_key, TASK_STREAM), trial)
    return task.draw_trial(key, tparams)


def choice_uniforms(task, set_key, learner, trial):
    """Learner ``learner``'s uniforms for one trial: float32 [max_steps], one per decision."""
    key = jax.random.fold_in(jax.random.fold_in(set_key, 1 + learner), trial)
    return jax.random.uniform(key, (task.max_steps,))


@dataclass(frozen=True)
class Trainer:
    """Static description of one training batch; builds the compiled chunk function.

    Memory layout (measured, see PERFORMANCE.md): the tables of all runs of a layer live in one
    2-D array ``[runs, cells_k * n_actions]``, and each step does one gather of R rows and one
    scatter of R values per layer. Everything else is the single-run code of the task and the
    learner, vmapped over the flat run axis. A vmapped per-run ``.at[].add`` compiles to a 5-index
    scatter that ran at half the speed on the 2-core CPU.
    """

    task: Any
    layers: Layers
    chunk: int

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
        draw = lambda key, tp: task_draws(task, key, trial, tp)  # noqa: E731
        reset_noise, step_noise = jax.vmap(jax.vmap(draw, (None, 0)), (0, None))(set_keys, tparams)
        choice = lambda key, learner: choice_uniforms(task, key, learner, trial)  # noqa: E731
        uniforms = jax.vmap(jax.vmap(choice, (None, 0)), (0, None))(
            set_keys, jnp.arange(n_learners)
        )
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
            return state, alive & ~done, succ | (alive & success), fresh

        cells_of = jax.vmap(lambda s, tp: L.layer_cells(layers, task.observe(s, tp)))

        def body(carry, xs):
            tables, state, alive, succ, finite, pend = carry
            u, z = xs
            cells = cells_of(state, tp_runs)
            rows = gather(tables, cells)
            # An ended episode decides at once: its terminal update is due.
            dec = None if decides is None else jax.vmap(decides)(state, tp_runs) | ~alive
            a, vals, inc = jax.vmap(choose)(rows, state, u, lp_runs, tp_runs, policy, pend, dec)
            tables = scatter(tables, pend, inc)
            finite = finite & jnp.all(jnp.isfinite(inc), axis=1)
            state, alive, succ, pend = jax.vmap(advance)(
                state, alive, succ, a, z, tp_runs, cells, vals, inc, pend, dec
            )
            return (tables, state, alive, succ, finite, pend), None

        carry = (
            tables,
            state0,
            jnp.ones(n, bool),
            jnp.zeros(n, bool),
            jnp.ones(n, bool),
            jax.tree.map(
                lambda x: jnp.broadcast_to(x, (n,) + x.shape), _no_pending(layers.n_layers)
            ),
        )
        xs = (uniforms.T, jax.tree.map(lambda x: jnp.moveaxis(x, 1, 0), step_noise))
        (tables, _, _, succ, finite, pend), _ = jax.lax.scan(body, carry, xs)
        # The last transition is terminal (done or time limit): target = r.
        q_sa = jax.vmap(L.total_value)(pend.vals, lp_runs)
        inc = lp_runs.alpha * jnp.where(pend.has & valid, pend.reward - q_sa, 0.0)[:, None]
        tables = scatter(tables, pend, inc)
        finite = finite & jnp.all(jnp.isfinite(inc), axis=1)
        return tables, (succ.reshape(swr), finite.reshape(swr))

    def chunk_fn(self, tables, set_keys, trial0, n_valid, lparams, tparams):
        """Advance all runs by ``chunk`` trials (those past ``n_valid`` learn nothing).

        Returns ``(tables, success, finite)``, the last two bool [S, W, R, chunk]: each trial's
        success, and whether every TD update of the run so far in that trial was finite.
        """

        def body(tables, i):
            return self._trial(tables, set_keys, trial0 + i, i < n_valid, lparams, tparams)

        tables, (succ, finite) = jax.lax.scan(body, tables, jnp.arange(self.chunk, dtype=jnp.int32))
        return tables, jnp.moveaxis(succ, 0, -1), jnp.moveaxis(finite, 0, -1)


class NonFiniteError(FloatingPointError):
    """A Q-value update was inf or NaN; the message names the learner, set and trial."""


@dataclass
class Progress:
    """Handed to ``on_chunk`` after each chunk.

    trial: trials completed; tables(): learner tables [W, S, L, cells, A] on the host;
    success(): bool [W, S, L + P, trial - start_trial] so far.
    """

    trial: int
    tables: Callable[[], tuple]
    success: Callable[[], np.ndarray]


@dataclass
class TrainResult:
    """What :func:`train` returns (host NumPy arrays).

    success: bool [W, S, L + P, trials], names in ``run_names`` (learners then references).
    tables: final tables, tuple over layers of float32 [W, S, L, cells_k, n_actions].
    snapshots: trial -> tables, taken after that many trials.
    """

    success: np.ndarray
    tables: tuple
    snapshots: dict[int, tuple]
    run_names: tuple[str, ...]
    compile_s: float
    run_s: float
    backend: str
    device: str


def sharded_chunk_fn(trainer: Trainer, devices: Sequence[Any]):
    """``trainer.chunk_fn`` spread over ``devices`` by sets (``shard_map``; each device runs
    whole sets, no communication), and the sharding of its set-major arrays."""
    if len(devices) == 1:
        return trainer.chunk_fn, jax.sharding.SingleDeviceSharding(devices[0])
    mesh = jax.sharding.Mesh(np.array(devices), ("sets",))
    P = jax.sharding.PartitionSpec
    fn = jax.shard_map(
        trainer.chunk_fn,
        mesh=mesh,
        in_specs=(P("sets"), P("sets"), P(), P(), P("sets"), P()),
        out_specs=(P("sets"), P("sets"), P("sets")),
        check_vma=False,
    )
    return fn, jax.sharding.NamedSharding(mesh, P("sets"))


def set_keys(seed: int, set_ids: Sequence[int]):
    root = jax.random.key(seed)
    return jax.vmap(lambda i: jax.random.fold_in(root, i))(jnp.asarray(set_ids, jnp.uint32))


def stack_learners(learners: dict[str, LearnerParams]) -> LearnerParams:
    """Stack named learner params along a leading L axis (in dict order)."""
    return jax.tree.map(lambda *xs: jnp.stack(xs), *learners.values())


def train(
    task,
    layers: Layers,
    tparams,
    lparams: LearnerParams,
    learner_names: Sequence[str],
    *,
    sets: int,
    trials: int,
    seed: int = 0,
    set_ids: Sequence[int] | None = None,
    chunk: int | None = None,
    snapshot_trials: Sequence[int] = (),
    on_chunk: Callable[[Progress], None] | None = None,
    tables=None,
    start_trial: int = 0,
    devices: Sequence[Any] | None = None,
) -> TrainResult:
    """Train every set x learner x sweep value for ``trials`` trials with one compiled function.

    Args:
      task: a task object (see the module docstring), e.g. ``CaptureTask()``.
      layers: the learner's nested meshes.
      tparams: task params; every leaf has a leading sweep axis W.
      lparams: learner params; leaves [W, L, ...] (one row per learner, named ``learner_names``).
      sets: number of independent sets (seeds); ``set_ids`` (default ``range(sets)``) names them:
        set i gives bit-identical numbers alone or in any batch.
      trials: trials (episodes) per run.
      chunk: trials per compiled call (default min(1000, trials)); never changes a number.
      snapshot_trials: trial counts after which every table is copied to the host.
      on_chunk: called with a :class:`Progress` after each chunk (progress bars, checkpoints).
      tables, start_trial: resume from saved learner tables [W, S, L, cells, A] after
        ``start_trial`` trials.
      devices: devices to spread the sets over (default: all local devices of the default
        backend); sets are padded to a multiple of their number and the padding is dropped.

    Returns a :class:`TrainResult`; ``success`` covers trials ``start_trial .. trials - 1``.
    """
    set_ids = list(range(sets)) if set_ids is None else list(set_ids)
    n_sets = len(set_ids)
    n_sweep = int(jax.tree.leaves(tparams)[0].shape[0])
    n_learners = int(lparams.epsilon.shape[-1])
    chunk = max(1, min(chunk or 1000, trials - start_trial or 1))
    trainer = Trainer(task=task, layers=layers, chunk=chunk)
    n_refs = len(trainer.reference_names)
    n_runs = n_learners + n_refs
    n_actions = layers.n_actions
    devices = list(devices) if devices is not None else jax.local_devices()
    n_dev = max(1, min(len(devices), n_sets))
    devices = devices[:n_dev]
    padded = -(-n_sets // n_dev) * n_dev
    pad_ids = set_ids + [max(set_ids) + 1 + i for i in range(padded - n_sets)]

    # Device layout: layer k is [S*W*R, cells_k * A], sets outermost so that each device holds a
    # contiguous block of whole sets. References are runs that never learn: all-zero params.
    def to_device(t):
        t = np.asarray(t, np.float32)
        t = np.concatenate([t, np.zeros(t.shape[:2] + (n_refs,) + t.shape[3:], np.float32)], 2)
        t = np.concatenate([t, np.zeros((n_sweep, padded - n_sets) + t.shape[2:], np.float32)], 1)
        return np.ascontiguousarray(t.transpose(1, 0, 2, 3, 4)).reshape(
            padded * n_sweep * n_runs, -1
        )

    def to_host(tabs):  # -> learners' tables [W, S, L, cells, A]
        return tuple(
            np.asarray(x)
            .reshape(padded, n_sweep, n_runs, size, n_actions)[:n_sets, :, :n_learners]
            .transpose(1, 0, 2, 3, 4)
            for x, size in zip(tabs, layers.sizes, strict=True)
        )

    lp = jax.tree.map(
        lambda x: jnp.broadcast_to(
            jnp.concatenate([x, jnp.zeros((n_sweep, n_refs) + x.shape[2:], x.dtype)], 1)[None],
            (padded, n_sweep, n_runs) + x.shape[2:],
        ),
        lparams,
    )
    keys = set_keys(seed, pad_ids)
    run_names = tuple(learner_names) + trainer.reference_names
    fn, shard = sharded_chunk_fn(trainer, devices)
    put = lambda x: jax.device_put(x, shard)  # noqa: E731
    if tables is None:  # zeros made on the device(s): a million runs need not fit the host
        rows = padded * n_sweep * n_runs
        dev_tables = tuple(
            jax.jit(lambda w=w: jnp.zeros((rows, w), jnp.float32), out_shardings=shard)()
            for w in (size * n_actions for size in layers.sizes)
        )
    else:
        dev_tables = tuple(put(to_device(t)) for t in tables)
    keys, lp = put(keys), jax.tree.map(put, lp)

    t0 = time.perf_counter()
    args = (jnp.int32(0), jnp.int32(0), lp, tparams)
    compiled = jax.jit(fn, donate_argnums=0).lower(dev_tables, keys, *args).compile()
    compile_s = time.perf_counter() - t0

    # Snapshots fall between chunks: the run is split into segments ending at each snapshot.
    stops = sorted({t for t in snapshot_trials if start_trial < t < trials} | {trials})
    snapshots: dict[int, tuple] = {}
    if start_trial in snapshot_trials:
        snapshots[start_trial] = to_host(dev_tables)
    outs = []
    done = start_trial
    t0 = time.perf_counter()
    for stop in stops:
        while done < stop:
            n = min(chunk, stop - done)
            dev_tables, succ, finite = compiled(
                dev_tables, keys, jnp.int32(done), jnp.int32(n), lp, tparams
            )
            finite = np.asarray(finite)[:n_sets, ..., :n]
            if not finite.all():
                s, w, r, t = np.argwhere(~finite)[np.argmin(np.argwhere(~finite)[:, 3])]
                raise NonFiniteError(
                    f"non-finite Q-value update in learner {run_names[r]} (set {set_ids[s]}, "
                    f"sweep value {w}) at trial {done + t + 1}"
                )
            outs.append(np.asarray(succ)[:n_sets, ..., :n])
            done += n
            if on_chunk is not None:
                on_chunk(
                    Progress(
                        trial=done,
                        tables=lambda t=dev_tables: to_host(t),
                        success=lambda o=tuple(outs): np.concatenate(o, -1).transpose(1, 0, 2, 3),
                    )
                )
        if stop in snapshot_trials:
            snapshots[stop] = to_host(dev_tables)
    jax.block_until_ready(dev_tables)
    run_s = time.perf_counter() - t0
    final = to_host(dev_tables)
    success = (
        np.concatenate(outs, axis=-1).transpose(1, 0, 2, 3)
        if outs
        else np.zeros((n_sweep, n_sets, n_runs, 0), bool)
    )
    return TrainResult(
        success=success,
        tables=final,
        snapshots=snapshots,
        run_names=run_names,
        compile_s=compile_s,
        run_s=run_s,
        backend=jax.default_backend(),
        device=f"{n_dev} x {devices[0].device_kind}",
    )
