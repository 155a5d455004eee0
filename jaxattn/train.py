"""The one-call batched trainer: every set of every learner (and every sweep value) at once.

Layout of a training batch: ``W`` sweep values x ``S`` sets x ``L`` learners, plus ``P`` reference
policies per set that act without learning. One compiled *chunk* function advances all of them by
``C`` trials; :func:`train` calls it ``ceil(trials / C)`` times (so a progress bar can move and
snapshots can be taken between chunks). Chunking never changes a number: every random draw is
keyed by ``(set id, stream, trial index)`` (:mod:`jaxattn.draws`), and trials past the end of the
run inside the last chunk update nothing (their learning rates are masked to zero).

A run's result depends only on its set id, learner, config and seed, never on how many runs
share the batch.

This module is the driver (chunks, snapshots, sharding over devices, the non-finite check). A
chunk runs one of two ways, chosen by ``backend``:
  * ``xla`` (:mod:`jaxattn.chunk_xla`): the single-run task and learner, vmapped; any task;
  * ``pallas`` (:mod:`jaxattn.chunk_pallas`): the whole chunk in one fused GPU kernel (on a CPU,
    interpreted: slow, for tests); tasks whose protocol is elementwise (the capture task);
  * ``auto``: ``pallas`` on a GPU when the task supports it, else ``xla``.
Both compute the same numbers (successes trial by trial; tables to float32 rounding).

The task protocol is described in :mod:`jaxattn.chunk_xla`.
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import functools
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from jaxattn import chunk_pallas, distributed
from jaxattn.chunk_xla import XlaChunk
from jaxattn.config import BACKENDS
from jaxattn.draws import set_keys
from jaxattn.learners import Layers, LearnerParams, stack_learners  # noqa: F401 (re-export)
from jaxattn.options import DEFAULT, FAST_CPU_COMPILE, CompileOptions  # noqa: F401 (re-export)


class NonFiniteError(FloatingPointError):
    """A Q-value update was inf or NaN; the message names the learner, set and trial."""


@dataclass
class Progress:
    """Handed to ``on_chunk`` after each chunk.

    trial: trials completed; tables(): learner tables [W, S, L, cells, A] on the host;
    success(): bool [W, S, L + P, trial - start_trial] so far. In a multi-process run
    (:mod:`jaxattn.distributed`) ``tables()`` gathers every process's sets: a collective, which
    every process must call after the same chunks.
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
    returns: each trial's return (the sum of its rewards), with ``record_returns``.
    """

    success: np.ndarray
    tables: tuple
    snapshots: dict[int, tuple]
    run_names: tuple[str, ...]
    compile_s: float
    run_s: float
    backend: str  # the platform, e.g. cpu or gpu
    device: str
    chunk_backend: str = "xla"  # the way chunks ran: xla or pallas
    returns: np.ndarray | None = None  # float32 like success, with record_returns


P = jax.sharding.PartitionSpec


def _mesh(devices: Sequence[Any]):
    """The devices as one mesh axis named ``sets``."""
    return jax.sharding.Mesh(np.array(devices), ("sets",))


def _over_sets(fn, devices: Sequence[Any], in_specs, out_specs):
    """``fn`` spread over ``devices`` by sets (``shard_map``; each device runs whole sets, no
    communication); ``fn`` itself on one device."""
    if len(devices) == 1:
        return fn
    return jax.shard_map(
        fn, mesh=_mesh(devices), in_specs=in_specs, out_specs=out_specs, check_vma=False
    )


def _sharding(devices: Sequence[Any], spec=None):
    """The sharding of an array whose axis named ``sets`` in ``spec`` (default: the first) is
    spread over ``devices``."""
    spec = P("sets") if spec is None else spec
    if len(devices) == 1:
        return jax.sharding.SingleDeviceSharding(devices[0])
    return jax.sharding.NamedSharding(_mesh(devices), spec)


def sharded_chunk_fn(trainer, devices: Sequence[Any]):
    """``trainer.chunk_fn`` spread over ``devices`` by sets, and the sharding of its set-major
    arrays (tables and every per-trial output are set-major)."""
    specs = (P("sets"), P("sets"), P(), P(), P("sets"), P())
    return _over_sets(trainer.chunk_fn, devices, specs, P("sets")), _sharding(devices)


def sharded_programs(trainer, devices: Sequence[Any]):
    """The fused chunk as two programs spread over ``devices`` by sets: ``trainer.draws_fn``
    (set keys, trial0, learner params, task params) and ``trainer.kernel_fn`` (tables, draws,
    n_valid, learner params, task params), and the sharding of the draws (their sets on
    ``trainer.draws_axis``)."""
    drawn = P("sets") if trainer.draws_axis == 0 else P(None, "sets")
    draws = _over_sets(trainer.draws_fn, devices, (P("sets"), P(), P("sets"), P()), drawn)
    specs = (P("sets"), drawn, P(), P("sets"), P())
    kernel = _over_sets(trainer.kernel_fn, devices, specs, P("sets"))
    return draws, kernel, _sharding(devices, drawn)


class _TwoPrograms:
    """A chunk run as the two compiled programs of :func:`sharded_programs`.

    :meth:`dispatch` sends the draws of chunks to come to the device now. Called with
    ``next_trial0``, a chunk also dispatches the next chunk's draws right after its kernel, so
    that the device computes them while the host reads this chunk's outputs. The draws depend
    on the set keys, the first trial and the parameters only, so they are the same bits whenever
    they are computed; a call takes the draws dispatched for its own ``trial0`` (and drops any
    for earlier trials), else draws its own. Draws dispatched ahead stay on the device until
    their chunk runs (a paper-scale chunk's are about 40 MB).
    """

    def __init__(self, draws, kernel):
        self.draws, self.kernel = draws, kernel
        self._ahead = {}  # first trial -> its chunk's draws, dispatched ahead

    def dispatch(self, set_keys, trial0s, lparams, tparams) -> None:
        """Dispatch the draws of the chunks that start at ``trial0s``."""
        for t in map(int, trial0s):
            if t not in self._ahead:
                self._ahead[t] = self.draws(set_keys, np.int32(t), lparams, tparams)

    def __call__(self, tables, set_keys, trial0, n_valid, lparams, tparams, next_trial0=None):
        t0 = int(trial0)
        drawn = self._ahead.pop(t0, None)
        self._ahead = {t: d for t, d in self._ahead.items() if t > t0}
        if drawn is None:
            drawn = self.draws(set_keys, trial0, lparams, tparams)
        out = self.kernel(tables, drawn, n_valid, lparams, tparams)
        if next_trial0 is not None:
            self.dispatch(set_keys, [next_trial0], lparams, tparams)
        return out


def chunk_runner(task, layers: Layers, chunk: int, backend: str = "auto", *,
                 record_returns: bool = False, platform: str | None = None,
                 options: CompileOptions = DEFAULT):  # fmt: skip
    """The object that runs a chunk (``XlaChunk`` or ``PallasChunk``) for ``backend``.

    ``auto`` takes the fused kernel on a GPU when the task supports it
    (:func:`jaxattn.chunk_pallas.unsupported`), else XLA; ``pallas`` off a GPU runs the kernel
    in interpret mode (slow: for tests).
    """
    if backend not in BACKENDS:
        raise ValueError(f"run.backend = {backend!r}: must be one of {', '.join(BACKENDS)}")
    platform = platform or jax.default_backend()
    if backend == "auto":
        ok = platform == "gpu" and chunk_pallas.unsupported(task) is None
        backend = "pallas" if ok else "xla"
    if backend == "xla":
        return XlaChunk(task=task, layers=layers, chunk=chunk, record_returns=record_returns)
    return chunk_pallas.PallasChunk(
        task=task,
        layers=layers,
        chunk=chunk,
        record_returns=record_returns,
        interpret=platform != "gpu",
        options=options,
    )


def lowering(trainer, runs: int | None = None, trials: int | None = None):
    """The context its chunk function is lowered in, for a run of ``runs`` (per device) x
    ``trials``: the chunk object's ``lowering`` if it has one (the fused kernel's:
    :meth:`jaxattn.chunk_pallas.PallasChunk.lowering`)."""
    if not hasattr(trainer, "lowering"):
        return contextlib.nullcontext()
    return trainer.lowering(runs, trials)


def replicated(shard):
    """The sharding that holds a whole array on every device of ``shard``."""
    if isinstance(shard, jax.sharding.NamedSharding):
        return jax.sharding.NamedSharding(shard.mesh, jax.sharding.PartitionSpec())
    return shard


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
    backend: str = "auto",
    record_returns: bool = False,
    options: CompileOptions = DEFAULT,
    on_compile: Callable[[], None] | None = None,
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
      devices: devices to spread the sets over (default: ``jax.devices()``, every device of
        every process in a multi-process run, each process computing the sets of its own);
        sets are padded to a multiple of their number and the padding is dropped.
      backend: how a chunk runs: ``auto`` (the fused kernel on a GPU when the task supports
        it, else XLA), ``xla`` or ``pallas`` (see :func:`chunk_runner`).
      record_returns: also return each trial's return (``TrainResult.returns``).
      options: kernel and compile choices (:class:`jaxattn.options.CompileOptions`); none of
        them changes a number.
      on_compile: called once the chunk is traced and lowered, just before XLA compiles it
        (the fused chunk's second program: its first compiles on a thread meanwhile). XLA's
        compile releases the interpreter, so work a caller starts on a thread here (its own
        imports, say) runs beside it instead of slowing the tracing.

    Returns a :class:`TrainResult`; ``success`` covers trials ``start_trial .. trials - 1``.
    """
    set_ids = list(range(sets)) if set_ids is None else list(set_ids)
    n_sets = len(set_ids)
    n_sweep = int(jax.tree.leaves(tparams)[0].shape[0])
    n_learners = int(lparams.epsilon.shape[-1])
    chunk = max(1, min(chunk or 1000, trials - start_trial or 1))
    # Every device of every process (jax.distributed): each process computes its own sets. A
    # multi-process mesh keeps every device (padding sets), so that every process takes part.
    devices = list(devices) if devices is not None else jax.devices()
    trainer = chunk_runner(
        task,
        layers,
        chunk,
        backend,
        record_returns=record_returns,
        platform=devices[0].platform,
        options=options,
    )
    n_refs = len(trainer.reference_names)
    n_runs = n_learners + n_refs
    n_actions = layers.n_actions
    n_dev = len(devices) if jax.process_count() > 1 else max(1, min(len(devices), n_sets))
    devices = devices[:n_dev]
    padded = -(-n_sets // n_dev) * n_dev
    pad_ids = set_ids + [max(set_ids) + 1 + i for i in range(padded - n_sets)]

    # Device layout: layer k is [S*W*L, cells_k * A] (the learners: references have no
    # tables), sets outermost so that each device holds a contiguous block of whole sets.
    def to_device(t):
        t = np.asarray(t, np.float32)
        t = np.concatenate([t, np.zeros((n_sweep, padded - n_sets) + t.shape[2:], np.float32)], 1)
        return np.ascontiguousarray(t.transpose(1, 0, 2, 3, 4)).reshape(
            padded * n_sweep * n_learners, -1
        )

    def to_host(tabs):  # -> learners' tables [W, S, L, cells, A]; a collective (multi-process)
        return tuple(
            distributed.gather(x)
            .reshape(padded, n_sweep, n_learners, size, n_actions)[:n_sets]
            .transpose(1, 0, 2, 3, 4)
            for x, size in zip(tabs, layers.sizes, strict=True)
        )

    lp = jax.tree.map(
        lambda x: np.broadcast_to(x[None], (padded,) + x.shape),
        jax.tree.map(np.asarray, lparams),
    )
    run_names = tuple(learner_names) + trainer.reference_names
    shard = _sharding(devices)
    two = options.two_programs and hasattr(trainer, "kernel_fn")
    # Host arrays go to the device(s) by slices, each process building its own shards.
    put = lambda x, s=shard: jax.make_array_from_callback(x.shape, s, lambda i: x[i])  # noqa: E731
    # The set keys and, for a fresh run, the zero tables, made on the device(s) by one small
    # program (a million runs' tables need not fit the host). It compiles and runs on a thread
    # while the chunk is traced from their shapes (XLA's compile releases the interpreter).
    rows = padded * n_sweep * n_learners
    widths = () if tables is not None else tuple(size * n_actions for size in layers.sizes)

    def make_inputs():
        return jax.jit(
            lambda: (set_keys(seed, pad_ids), *(jnp.zeros((rows, w), jnp.float32) for w in widths)),
            out_shardings=shard,
        )()

    spec = lambda shape, dtype: jax.ShapeDtypeStruct(shape, dtype, sharding=shard)  # noqa: E731
    # The chunks, (first trial, trials): snapshots fall between chunks, so the run is split
    # into segments ending at each snapshot.
    stops = sorted({t for t in snapshot_trials if start_trial < t < trials} | {trials})
    schedule, done = [], start_trial
    for stop in stops:
        while done < stop:
            schedule.append((done, min(chunk, stop - done)))
            done += schedule[-1][1]
    with concurrent.futures.ThreadPoolExecutor(2, thread_name_prefix="jaxattn-compile") as pool:
        made = pool.submit(make_inputs)
        given = None if tables is None else tuple(put(to_device(t)) for t in tables)
        tparams = jax.tree.map(lambda x: put(np.asarray(x), replicated(shard)), tparams)
        lp = jax.tree.map(put, lp)

        t0 = time.perf_counter()
        key_spec = spec((padded,), jax.eval_shape(lambda: set_keys(seed, [0])).dtype)
        table_specs = given or tuple(spec((rows, w), jnp.float32) for w in widths)
        compile_options = options.compiler_options(devices[0].platform)
        per_device = padded // n_dev * n_sweep * n_runs
        with lowering(trainer, per_device, trials - start_trial):
            if two:
                # The kernel, whose compile is the longer, is lowered first and compiled on a
                # thread while the draws are traced, lowered and compiled here: the kernel is
                # traced with the draws' shapes from one trial's draw of the task.
                draws_fn, kernel_fn, draws_shard = sharded_programs(trainer, devices)
                draws = jax.jit(draws_fn)
                draw_args = (key_spec, np.int32(0), lp, tparams)
                drawn = jax.tree.map(
                    lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=draws_shard),
                    trainer.draws_shapes(lp, tparams),
                )
                kernel = jax.jit(kernel_fn, donate_argnums=0).lower(
                    table_specs, drawn, np.int32(0), lp, tparams
                )
                kernel_compiled = pool.submit(kernel.compile, compiler_options=compile_options)
                lowered = draws.lower(*draw_args)
            else:
                fn, _ = sharded_chunk_fn(trainer, devices)
                args = (np.int32(0), np.int32(0), lp, tparams)
                lowered = jax.jit(fn, donate_argnums=0).lower(table_specs, key_spec, *args)
        if on_compile is not None:
            on_compile()
        run_chunk = lowered.compile(compiler_options=compile_options)
        keys, *zeros = made.result()
        if two:
            # the first chunks' draws, computed on the device while the kernel compiles
            run_chunk = _TwoPrograms(run_chunk, None)
            per_chunk = sum(math.prod(x.shape) * x.dtype.itemsize for x in jax.tree.leaves(drawn))
            n_ahead = options.draws_ahead_bytes * n_dev // max(1, per_chunk)
            run_chunk.dispatch(keys, [t for t, _ in schedule[:n_ahead]], lp, tparams)
            run_chunk.kernel = kernel_compiled.result()
        compile_s = time.perf_counter() - t0
    dev_tables = given or tuple(zeros)

    snapshots: dict[int, tuple] = {}
    if start_trial in snapshot_trials:
        snapshots[start_trial] = to_host(dev_tables)
    outs, rets = [], []
    host_tables = functools.cache(lambda t=dev_tables: to_host(t))
    t0 = time.perf_counter()
    for done, n in schedule:
        # the two programs' next draws, dispatched before this chunk's outputs are read
        ahead = {"next_trial0": done + n} if two and done + n < trials else {}
        dev_tables, per_trial = run_chunk(
            dev_tables, keys, np.int32(done), np.int32(n), lp, tparams, **ahead
        )
        finite = distributed.gather(per_trial["finite"])[:n_sets, ..., :n]
        if not finite.all():
            s, w, r, t = np.argwhere(~finite)[np.argmin(np.argwhere(~finite)[:, 3])]
            raise NonFiniteError(
                f"non-finite Q-value update in learner {run_names[r]} (set {set_ids[s]}, "
                f"sweep value {w}) at trial {done + t + 1}"
            )
        outs.append(distributed.gather(per_trial["success"])[:n_sets, ..., :n])
        if record_returns:
            rets.append(distributed.gather(per_trial["returns"])[:n_sets, ..., :n])
        host_tables = functools.cache(lambda t=dev_tables: to_host(t))  # copied once
        if on_chunk is not None:
            on_chunk(
                Progress(
                    trial=done + n,
                    tables=host_tables,
                    success=lambda o=tuple(outs): np.concatenate(o, -1).transpose(1, 0, 2, 3),
                )
            )
        if done + n in snapshot_trials:  # every snapshot trial in the run ends a chunk
            snapshots[done + n] = host_tables()
    jax.block_until_ready(dev_tables)
    run_s = time.perf_counter() - t0
    final = host_tables()

    def joined(parts, dtype):  # chunks [S, W, R, n] -> [W, S, R, trials]
        if not parts:
            return np.zeros((n_sweep, n_sets, n_runs, 0), dtype)
        return np.concatenate(parts, axis=-1).transpose(1, 0, 2, 3)

    success = joined(outs, bool)
    return TrainResult(
        success=success,
        tables=final,
        snapshots=snapshots,
        run_names=run_names,
        compile_s=compile_s,
        run_s=run_s,
        backend=devices[0].platform,
        device=f"{n_dev} x {devices[0].device_kind}"
        + (f" ({jax.process_count()} processes)" if jax.process_count() > 1 else ""),
        chunk_backend="pallas" if isinstance(trainer, chunk_pallas.PallasChunk) else "xla",
        returns=joined(rets, np.float32) if record_returns else None,
    )
