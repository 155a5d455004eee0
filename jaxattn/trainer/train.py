"""The one-call batched trainer: every set of every learner (and every sweep value) at once.

Layout of a training batch: ``W`` sweep values x ``S`` sets x ``L`` learners, plus ``P`` reference
policies per set that act without learning. One compiled *chunk* function advances all of them by
``C`` trials; :func:`train` calls it ``ceil(trials / C)`` times (so a progress bar can move and
snapshots can be taken between chunks). Chunking never changes a number: every random draw is
keyed by ``(set id, stream, trial index)`` (:mod:`jaxattn.core.draws`), and trials past the end of
the run inside the last chunk update nothing (their learning rates are masked to zero).

A run's result depends only on its set id, learner, config and seed, never on how many runs
share the batch.

:func:`train` is the recipe: check the inputs (:func:`check_inputs`), plan the chunks
(:func:`schedule`), place the sets on the devices (:class:`Placement`), compile the chunk
(:func:`compile_chunk`), run the chunks, checking every increment was finite
(:func:`check_finite`). A chunk runs one of two ways, chosen by ``backend``:
  * ``xla`` (:mod:`jaxattn.trainer.chunk_xla`): the single-run task and learner, vmapped; any task;
  * ``pallas`` (:mod:`jaxattn.trainer.chunk_pallas`): the whole chunk in one fused GPU kernel
    (on a CPU, interpreted: slow, for tests); tasks whose protocol is elementwise (the capture
    task);
  * ``auto``: ``pallas`` on a GPU when the task supports it, else ``xla``.
Both run the one algorithm of :mod:`jaxattn.core.algorithm` and compute the same numbers.

The task protocol is :class:`jaxattn.trainer.protocol.Task`.
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import functools
import math
import os
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import NamedSharding, PartitionSpec, SingleDeviceSharding

from jaxattn.core import checks
from jaxattn.core.analysis import per_set_final
from jaxattn.core.draws import set_keys
from jaxattn.core.errors import ConfigError
from jaxattn.core.learners import Layers, LearnerParams, stack_learners
from jaxattn.trainer import chunk_pallas, distributed, protocol
from jaxattn.trainer.chunk_xla import XlaChunk
from jaxattn.trainer.options import BACKENDS, DEFAULT, FAST_CPU_COMPILE, CompileOptions  # noqa: F401 (re-export)

SETS = PartitionSpec("sets")  # an array whose leading axis is the sets, spread over devices
WHOLE = PartitionSpec()  # an array every device holds whole


class NonFiniteError(FloatingPointError):
    """A Q-value update was inf or NaN; the message names the learner, set and trial, and
    ``run`` (its index among the runs), ``set_id``, ``sweep`` (the sweep value's index) and
    ``trial`` (the trial's index) hold them."""

    def __init__(self, message: str, *, run: int, set_id: int, sweep: int, trial: int):
        super().__init__(message)
        self.run, self.set_id, self.sweep, self.trial = run, set_id, sweep, trial


@dataclass
class Progress:
    """Handed to ``on_chunk`` after each chunk.

    trial: trials completed; tables(): learner tables [W, S, L, cells, A] on the host;
    success(): bool [W, S, L + P, trial - start_trial] so far. In a multi-process run
    (:mod:`jaxattn.trainer.distributed`) ``tables()`` gathers every process's sets: a collective,
    which every process must call after the same chunks.
    """

    trial: int
    tables: Callable[[], tuple]
    success: Callable[[], np.ndarray]


class RunsByName:
    """Results by run name, for a dataclass with ``run_names`` and ``success`` bool
    [W, S, runs, trials] (:class:`TrainResult`, the evaluation's ``Evaluation``)."""

    _kind = "result"  # what an unknown name is not a run of, in the error

    def _index(self, name: str) -> int:
        if name not in self.run_names:
            raise KeyError(
                f"{name!r}: not a run of this {self._kind} ({', '.join(self.run_names)})"
            )
        return self.run_names.index(name)

    def success_of(self, name: str) -> np.ndarray:
        """Learner's or reference's ``name`` per-trial success: bool [W, S, trials]."""
        return self.success[:, :, self._index(name)]


@dataclass
class TrainResult(RunsByName):
    """What :func:`train` returns (host NumPy arrays).

    success: bool [W, S, L + P, trials], names in ``run_names`` (learners then references).
    tables: final tables, tuple over layers of float32 [W, S, L, cells_k, n_actions].
    snapshots: trial -> tables, taken after that many trials.
    returns: each trial's return (the sum of its rewards), with ``record_returns``.

    By name, without index arithmetic: :meth:`success_of`, :meth:`tables_of` and
    :meth:`final_success`.
    """

    success: np.ndarray
    tables: tuple
    snapshots: dict[int, tuple]
    run_names: tuple[str, ...]
    compile_s: float
    run_s: float
    platform: str  # the devices' platform, e.g. cpu or gpu
    device: str
    chunk_backend: str = "xla"  # the chunk path that ran (``backend`` resolved): xla or pallas
    returns: np.ndarray | None = None  # float32 like success, with record_returns

    def tables_of(self, name: str) -> tuple:
        """Learner ``name``'s final tables: tuple over layers of float32 [W, S, cells_k, A]."""
        i = self._index(name)
        if i >= self.tables[0].shape[2]:
            raise KeyError(f"{name!r} is a reference policy: it learns no tables")
        return tuple(t[:, :, i] for t in self.tables)

    def final_success(self, name: str) -> np.ndarray:
        """``name``'s final success rate per sweep value, float64 [W]: the mean over sets and
        over the last :func:`~jaxattn.core.analysis.final_window` trials (the figures'
        ``final_success``)."""
        return per_set_final(self.success_of(name)).mean(axis=1)


def _device_mesh(devices: Sequence[Any]):
    """The devices as one device-mesh axis named ``sets``."""
    return jax.sharding.Mesh(np.array(devices), ("sets",))


def _over_sets(fn, devices: Sequence[Any], in_specs, out_specs):
    """``fn`` spread over ``devices`` by sets (``shard_map``; each device runs whole sets, no
    communication); ``fn`` itself on one device."""
    if len(devices) == 1:
        return fn
    return jax.shard_map(
        fn, mesh=_device_mesh(devices), in_specs=in_specs, out_specs=out_specs, check_vma=False
    )


def _sharding(devices: Sequence[Any], spec=SETS):
    """The sharding of an array whose axis named ``sets`` in ``spec`` is spread over
    ``devices``."""
    if len(devices) == 1:
        return SingleDeviceSharding(devices[0])
    return NamedSharding(_device_mesh(devices), spec)


def sharded_chunk_fn(trainer, devices: Sequence[Any]):
    """``trainer.chunk_fn`` spread over ``devices`` by sets, and the sharding of its set-major
    arrays (tables and every per-trial output are set-major)."""
    specs = (SETS, SETS, WHOLE, WHOLE, SETS, WHOLE)
    return _over_sets(trainer.chunk_fn, devices, specs, SETS), _sharding(devices)


def sharded_programs(trainer, devices: Sequence[Any]):
    """The fused chunk as two programs spread over ``devices`` by sets: ``trainer.draws_fn``
    (set keys, trial0, learner params, task params) and ``trainer.kernel_fn`` (tables, draws,
    n_valid, learner params, task params), and the sharding of the draws (their sets on
    ``trainer.draws_axis``)."""
    drawn = SETS if trainer.draws_axis == 0 else PartitionSpec(None, "sets")
    draws = _over_sets(trainer.draws_fn, devices, (SETS, WHOLE, SETS, WHOLE), drawn)
    specs = (SETS, drawn, WHOLE, SETS, WHOLE)
    kernel = _over_sets(trainer.kernel_fn, devices, specs, SETS)
    return draws, kernel, _sharding(devices, drawn)


class _TwoPrograms:
    """A chunk run as the two compiled programs of :func:`sharded_programs`.

    :meth:`dispatch` sends the draws of chunks to come to the device now. Called with
    ``next_trial0``, a chunk also dispatches the next chunk's draws right after its kernel, so
    that the device computes them while the host reads this chunk's outputs. The draws depend
    on the set keys, the first trial and the parameters only, so they are the same bits whenever
    they are computed; a call takes the draws dispatched for its own ``trial0`` (and drops any
    for earlier trials), else draws its own. Draws dispatched ahead stay on the device until
    their chunk runs.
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
    (:func:`jaxattn.trainer.chunk_pallas.unsupported`), else XLA; ``pallas`` off a GPU runs the
    kernel in interpret mode (slow: for tests).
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
    :meth:`jaxattn.trainer.chunk_pallas.PallasChunk.lowering`)."""
    if not hasattr(trainer, "lowering"):
        return contextlib.nullcontext()
    return trainer.lowering(runs, trials)


def replicated(shard):
    """The sharding that holds a whole array on every device of ``shard``."""
    if isinstance(shard, NamedSharding):
        return NamedSharding(shard.mesh, WHOLE)
    return shard


# -- the boundary: what train() is given ---------------------------------------------------------


def _leading(x) -> tuple:
    return tuple(np.shape(x))


def check_inputs(task, layers: Layers, tparams, lparams, learner_names):
    """``(tparams, lparams, names)`` as :func:`train` runs them, or a one-line error naming
    the argument, what it expects and what came.

    Accepted as well as the batched forms: ``lparams`` as a mapping name -> ``LearnerParams``
    (:func:`jaxattn.core.learners.presets`; ``learner_names`` then defaults to its keys), or stacked
    without the sweep axis (leaves ``[L, ...]``), and ``tparams`` without it (scalar leaves):
    the axis of one sweep value is added. ``learner_names`` are distinct strings; the params'
    values keep :func:`check_learner_params` and :func:`check_task_params`.
    """
    protocol.check_task(task)
    if isinstance(lparams, Mapping):
        if not all(isinstance(v, LearnerParams) for v in lparams.values()):
            raise TypeError("train: lparams as a mapping must map names to LearnerParams")
        names = tuple(lparams) if learner_names is None else _names(learner_names)
        lparams = stack_learners(dict(lparams))
    elif isinstance(lparams, LearnerParams):
        names = None if learner_names is None else _names(learner_names)
    else:
        raise TypeError(
            f"train: lparams must be LearnerParams (leaves [W, L, ...]) or a mapping name -> "
            f"LearnerParams (presets()), got {type(lparams).__name__}"
        )
    eps = _leading(lparams.epsilon)
    if len(eps) == 1:  # [L]: one sweep value
        lparams = jax.tree.map(lambda x: np.asarray(x)[None], lparams)
        eps = _leading(lparams.epsilon)
    if len(eps) != 2:
        raise ValueError(
            f"train: lparams.epsilon must be [W, L] (sweep values x learners) or [L], got shape "
            f"{eps}; stack named learners with stack_learners()"
        )
    k = layers.n_layers
    for field in ("alpha", "lam"):
        shape = _leading(getattr(lparams, field))
        if shape != eps + (k,):
            raise ValueError(
                f"train: lparams.{field} must be [W, L, K] = {eps + (k,)} (K = {k} layers), "
                f"got shape {shape}"
            )
    if names is None:
        raise TypeError("train: learner_names is required with stacked LearnerParams")
    if len(names) != len(set(names)) or not all(isinstance(n, str) for n in names):
        raise ConfigError("train: learner_names", names, "must be distinct strings")
    if len(names) != eps[1]:
        raise ValueError(
            f"train: learner_names has {len(names)} names ({', '.join(names)}) for "
            f"{eps[1]} learners in lparams"
        )
    check_learner_params(lparams)
    tparams = _with_sweep_axis(tparams, eps[0])
    check_task_params(task, tparams)
    _check_observation(task, layers, tparams)
    return tparams, lparams, names


def _names(learner_names) -> tuple:
    if isinstance(learner_names, str | bytes) or not isinstance(learner_names, Sequence):
        raise ConfigError(
            "train: learner_names", learner_names, "must be a sequence of distinct strings"
        )
    return tuple(learner_names)


def _values(x) -> list | None:
    """The distinct values of a concrete array as Python numbers (integers where whole), or
    None for a value only known when traced, or held in part by other processes."""
    if isinstance(x, jax.core.Tracer) or (isinstance(x, jax.Array) and not x.is_fully_addressable):
        return None
    a = np.asarray(x)
    if a.dtype.kind not in "biuf":
        return None
    return np.unique(a).tolist()


def _first_problem(rule: checks.Rule, values: list):
    """``(value, what is wrong)`` of the first value that breaks ``rule``, or None."""
    for v in values:
        if rule.integer and isinstance(v, float) and v.is_integer():
            v = int(v)
        why = rule.problem(v)
        if why is not None:
            return v, why
    return None


def check_learner_params(lparams: LearnerParams) -> None:
    """Refuse learner params that break the rules of the command's ``learner`` fields
    (:data:`jaxattn.core.checks.LEARNER`), in one line naming the field
    (:class:`~jaxattn.core.errors.ConfigError`); values known only when traced are not
    checked."""
    for name, rule in checks.LEARNER.items():
        values = _values(getattr(lparams, name))
        bad = None if values is None else _first_problem(rule, values)
        if bad is not None:
            raise ConfigError(f"learner.{name}", *bad)


def _leaf_name(path) -> str:
    parts = []
    for key in path:
        for attr in ("name", "key", "idx"):
            if hasattr(key, attr):
                parts.append(str(getattr(key, attr)))
                break
        else:
            parts.append(str(key))
    return ".".join(parts)


def _generic_rule(values_dtype) -> checks.Rule | None:
    """What a leaf without a rule of its task keeps: a float one a finite number float32
    holds, a wider integer one a number int32 (uint32) holds."""
    kind, size = values_dtype.kind, values_dtype.itemsize
    if kind == "f":
        return checks.FINITE
    if kind in "iu" and size > 4:
        return checks.INT32 if kind == "i" else checks.UINT32
    return None


def check_task_params(task, tparams) -> None:
    """Refuse task params that break the task's ``param_rules`` (leaf name ->
    :class:`jaxattn.core.checks.Rule`; the capture task's are the command's ``task`` fields'),
    or, for any other leaf, a float that float32 cannot hold finite or an integer that int32
    cannot hold, in one line naming the field ``task.NAME``
    (:class:`~jaxattn.core.errors.ConfigError`). Values known only when traced are not
    checked."""
    rules = getattr(task, "param_rules", None) or {}
    for path, leaf in jax.tree_util.tree_flatten_with_path(tparams)[0]:
        name = _leaf_name(path)
        values = _values(leaf)
        if values is None:
            continue
        rule = rules[name] if name in rules else _generic_rule(np.asarray(leaf).dtype)
        bad = None if rule is None else _first_problem(rule, values)
        if bad is not None:
            raise ConfigError(f"task.{name}", *bad)


def check_tables(tables, layers: Layers, n_sweep: int, n_sets: int, n_learners: int,
                 where: str = "train") -> tuple:  # fmt: skip
    """``tables`` (a resume's, or an evaluation's) as float32 arrays, or a one-line
    ``ValueError`` naming the shapes expected: one array of floats per layer, [W, S, L,
    cells_k, A], every value finite in float32."""
    want = [(n_sweep, n_sets, n_learners, size, layers.n_actions) for size in layers.sizes]
    arrays = None
    if isinstance(tables, Sequence) and not isinstance(tables, str | bytes):
        arrays = [np.asarray(t) for t in tables]
    got = "not a sequence of arrays" if arrays is None else [f"{a.dtype} {a.shape}" for a in arrays]
    if (
        arrays is None
        or [a.shape for a in arrays] != want
        or any(a.dtype.kind != "f" for a in arrays)
    ):
        raise ValueError(
            f"{where}: tables must be one array [W, S, L, cells_k, A] of floats per layer, "
            f"shapes {want}; got {got}"
        )
    with np.errstate(over="ignore"):
        arrays = tuple(a.astype(np.float32, copy=False) for a in arrays)
    if not all(np.isfinite(a).all() for a in arrays):
        raise ValueError(f"{where}: tables hold inf or NaN (as float32)")
    return arrays


def _physical_memory() -> int | None:
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        return None


def check_host_memory(*, n_sweep: int, n_sets: int, n_runs: int, n_learners: int, trials: int,
                      layers: Layers, snapshots: int, record_returns: bool) -> None:  # fmt: skip
    """Refuse (:class:`~jaxattn.core.errors.ConfigError`) a run whose host results cannot fit
    this machine's memory: the success bool [W, S, runs, trials] (with ``record_returns``, the
    returns too, float32) and the tables, float32, once and once per snapshot."""
    total = _physical_memory()
    per_trial = n_sweep * n_sets * n_runs * (5 if record_returns else 1)
    tables = n_sweep * n_sets * n_learners * sum(layers.sizes) * layers.n_actions * 4
    need = per_trial * trials + tables * (1 + snapshots)
    if total is not None and need > total:
        raise ConfigError(
            "train: trials",
            trials,
            f"the results of {n_sets} sets x {n_sweep} sweep values x {n_runs} runs need about "
            f"{need / 2**30:.1f} GB of host memory, above this machine's {total / 2**30:.1f} GB",
        )


def _with_sweep_axis(tparams, n_sweep: int):
    leaves = jax.tree.leaves(tparams)
    if not leaves:
        raise ValueError("train: tparams has no array leaves (task params with a sweep axis W)")
    if all(np.ndim(x) == 0 for x in leaves):  # unbatched: one sweep value
        tparams = jax.tree.map(lambda x: np.asarray(x)[None], tparams)
        leaves = jax.tree.leaves(tparams)
    sizes = {np.shape(x)[0] if np.ndim(x) else None for x in leaves}
    if sizes != {n_sweep}:
        raise ValueError(
            f"train: every tparams leaf must have the sweep axis W = {n_sweep} of lparams "
            f"first, got leading sizes {sorted(sizes, key=str)}"
        )
    return tparams


def _check_observation(task, layers: Layers, tparams) -> None:
    """The task's observation has one value per mesh dimension (traced on shapes only)."""
    one = jax.tree.map(lambda x: jax.ShapeDtypeStruct(np.shape(x)[1:], np.asarray(x).dtype),
                       tparams)  # fmt: skip
    key = jax.eval_shape(lambda: jax.random.key(0))

    def first_obs(key, tp):
        reset, _ = task.draw_trial(key, tp)
        return task.observe(task.reset_from_noise(reset, tp), tp)

    obs = jax.eval_shape(first_obs, key, one)
    if tuple(obs.shape) != (layers.mesh.ndim,):
        raise ValueError(
            f"train: task {type(task).__name__}.observe gives shape {tuple(obs.shape)}, but "
            f"the layers' mesh has {layers.mesh.ndim} dimensions: expected ({layers.mesh.ndim},)"
        )


_CHUNK = checks.Rule(lo=1, integer=True, text="must be None or an integer >= 1")


def _rule(name: str, value, rule: checks.Rule) -> None:
    rule.check(f"train: {name}", checks.whole(value))


def check_sizes(*, sets, trials, seed, set_ids, chunk, start_trial, snapshot_trials) -> None:
    """Refuse (:class:`~jaxattn.core.errors.ConfigError`, one line naming the argument and what
    is allowed) sizes no run can have, by the rules of :mod:`jaxattn.core.checks`: ``sets`` in
    ``[1, 10**7]``, ``trials`` in ``[1, 2**31]`` (trial indices are int32), ``chunk`` None or
    >= 1, ``start_trial`` in ``[0, trials]``, ``seed`` in ``[0, 2**32)``, ``set_ids`` ``sets``
    distinct integers in ``[0, 2**32)``, ``snapshot_trials`` integers in ``[0, trials]``."""
    _rule("sets", sets, checks.SETS)
    _rule("trials", trials, checks.TRIALS)
    if chunk is not None:
        _rule("chunk", chunk, _CHUNK)
    within = f"must be an integer in [0, trials={trials}]"
    _rule("start_trial", start_trial, checks.Rule(lo=0, hi=trials, integer=True, text=within))
    _rule("seed", seed, checks.SEED)
    if set_ids is not None and not _ids_ok(set_ids, sets):
        raise ConfigError(
            "train: set_ids", set_ids, f"must be sets={sets} distinct integers in [0, 2**32)"
        )
    for t in snapshot_trials:
        if checks.Rule(lo=0, hi=trials, integer=True).problem(checks.whole(t)):
            raise ConfigError("train: snapshot_trials", tuple(snapshot_trials), f"each {within}")


def _ids_ok(set_ids, sets: int) -> bool:
    if isinstance(set_ids, str | bytes) or not hasattr(set_ids, "__iter__"):
        return False
    ids = [checks.whole(i) for i in set_ids]
    bad = any(checks.UINT32.problem(i) for i in ids)
    return not bad and len(ids) == sets and len(set(ids)) == len(ids)


def schedule(start_trial: int, trials: int, chunk: int, snapshot_trials=()) -> list:
    """The chunks of a run, ``(first trial, trials)``: at most ``chunk`` trials each, split so
    that every snapshot trial ends a chunk."""
    stops = sorted({t for t in snapshot_trials if start_trial < t < trials} | {trials})
    out, done = [], start_trial
    for stop in stops:
        while done < stop:
            out.append((done, min(chunk, stop - done)))
            done += out[-1][1]
    return out


class Placement:
    """Where the sets of a run live: ``n_dev`` devices, each holding a contiguous block of whole
    sets (padded to a multiple of ``n_dev``; the padding is computed and dropped). Device layout
    of layer k's tables: ``[S*W*L, cells_k * A]``, sets outermost (the learners: references
    have no tables)."""

    def __init__(self, devices, set_ids, n_sweep: int, n_learners: int, layers: Layers):
        n_sets = len(set_ids)
        # Every device of every process (jax.distributed): each process computes its own
        # sets. A multi-process mesh keeps every device (padding sets), so every process
        # takes part.
        n_dev = len(devices) if jax.process_count() > 1 else max(1, min(len(devices), n_sets))
        self.devices = list(devices)[:n_dev]
        self.n_dev, self.n_sets, self.n_sweep, self.n_learners = n_dev, n_sets, n_sweep, n_learners
        self.layers = layers
        self.padded = -(-n_sets // n_dev) * n_dev
        pad = [(max(set_ids) + 1 + i) % 2**32 for i in range(self.padded - n_sets)]
        self.pad_ids = list(set_ids) + pad
        self.rows = self.padded * n_sweep * n_learners
        self.shard = _sharding(self.devices)

    def put(self, x, sharding=None):
        """A host array onto the devices, by slices (each process builds its own shards)."""
        return jax.make_array_from_callback(x.shape, sharding or self.shard, lambda i: x[i])

    def to_device(self, t):
        """Host tables [W, S, L, cells, A] -> the device layout [S*W*L, cells * A]."""
        t = np.asarray(t, np.float32)
        pad = np.zeros((self.n_sweep, self.padded - self.n_sets) + t.shape[2:], np.float32)
        t = np.concatenate([t, pad], 1).transpose(1, 0, 2, 3, 4)
        return self.put(np.ascontiguousarray(t).reshape(self.rows, -1))

    def to_host(self, tabs) -> tuple:
        """Device tables -> [W, S, L, cells, A] on the host; a collective (multi-process)."""
        shape = (self.padded, self.n_sweep, self.n_learners)
        return tuple(
            distributed.gather(x)
            .reshape(shape + (size, self.layers.n_actions))[: self.n_sets]
            .transpose(1, 0, 2, 3, 4)
            for x, size in zip(tabs, self.layers.sizes, strict=True)
        )

    def lparams(self, lparams):
        """Learner params [W, L, ...] -> [S_padded, W, L, ...] on the devices."""
        lp = jax.tree.map(np.asarray, lparams)
        return jax.tree.map(
            lambda x: self.put(np.broadcast_to(x[None], (self.padded,) + x.shape)), lp
        )

    def spec(self, shape, dtype):
        return jax.ShapeDtypeStruct(shape, dtype, sharding=self.shard)


class _Compiled:
    """A compiled chunk (``run``), its inputs made on the devices (set ``keys``, the zero
    ``tables`` of a fresh run) and the time it took."""

    def __init__(self, run, keys, tables, compile_s: float, two: bool):
        self.run, self.keys, self.tables, self.compile_s, self.two = (
            run,
            keys,
            tables,
            compile_s,
            two,
        )


def compile_chunk(trainer, place: Placement, lp, tparams, *, seed: int, given, chunks,
                  trials: int, options: CompileOptions, on_compile=None) -> _Compiled:  # fmt: skip
    """Trace, lower and compile the chunk for ``place``, with the set keys and (a fresh run,
    ``given`` None) zero tables made on the devices by a small program on a thread meanwhile
    (XLA's compile releases the interpreter). The fused chunk with ``options.two_programs``
    compiles as two programs on two threads at once, its draws and its kernel, and dispatches
    the first ``chunks``' draws while the kernel still compiles."""
    two = options.two_programs and hasattr(trainer, "kernel_fn")
    widths = (
        () if given is not None else tuple(s * place.layers.n_actions for s in place.layers.sizes)
    )
    make = jax.jit(
        lambda: (set_keys(seed, place.pad_ids),
                 *(jnp.zeros((place.rows, w), jnp.float32) for w in widths)),
        out_shardings=place.shard,
    )  # fmt: skip
    key_spec = place.spec((place.padded,), jax.eval_shape(lambda: set_keys(seed, [0])).dtype)
    table_specs = given or tuple(place.spec((place.rows, w), jnp.float32) for w in widths)
    compiler_options = options.compiler_options(place.devices[0].platform)
    n_runs = trainer_runs(trainer, lp)
    with concurrent.futures.ThreadPoolExecutor(2, thread_name_prefix="jaxattn-compile") as pool:
        made = pool.submit(make)
        t0 = time.perf_counter()
        with lowering(trainer, place.padded // place.n_dev * place.n_sweep * n_runs, trials):
            if two:
                # the kernel, whose compile is the longer, is lowered first and compiles on a
                # thread while the draws are traced, lowered and compiled here
                draws_fn, kernel_fn, drawn = _two_programs(trainer, place, lp, tparams)
                kernel = jax.jit(kernel_fn, donate_argnums=0).lower(
                    table_specs, drawn, np.int32(0), lp, tparams
                )
                kernel_compiled = pool.submit(kernel.compile, compiler_options=compiler_options)
                lowered = jax.jit(draws_fn).lower(key_spec, np.int32(0), lp, tparams)
            else:
                fn, _ = sharded_chunk_fn(trainer, place.devices)
                args = (np.int32(0), np.int32(0), lp, tparams)
                lowered = jax.jit(fn, donate_argnums=0).lower(table_specs, key_spec, *args)
        if on_compile is not None:
            on_compile()
        run = lowered.compile(compiler_options=compiler_options)
        keys, *zeros = made.result()
        if two:
            run = _TwoPrograms(run, None)
            per_chunk = sum(math.prod(x.shape) * x.dtype.itemsize for x in jax.tree.leaves(drawn))
            n_ahead = options.draws_ahead_bytes * place.n_dev // max(1, per_chunk)
            run.dispatch(keys, [t for t, _ in chunks[:n_ahead]], lp, tparams)
            run.kernel = kernel_compiled.result()
        return _Compiled(run, keys, given or tuple(zeros), time.perf_counter() - t0, two)


def trainer_runs(trainer, lp) -> int:
    """Runs per (set, sweep value): the learners and the references."""
    return int(lp.epsilon.shape[-1]) + len(trainer.reference_names)


def _two_programs(trainer, place: Placement, lp, tparams):
    """The fused chunk's two programs for ``place`` (:func:`sharded_programs`) and the shapes of
    the draws the kernel takes, from one trial's draw of the task (no trace of the chunk's
    draws)."""
    draws_fn, kernel_fn, draws_shard = sharded_programs(trainer, place.devices)
    drawn = jax.tree.map(
        lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=draws_shard),
        trainer.draws_shapes(lp, tparams),
    )
    return draws_fn, kernel_fn, drawn


def check_finite(finite: np.ndarray, run_names, set_ids, first_trial: int) -> None:
    """Raise :class:`NonFiniteError` at the first trial of a chunk whose increments were not all
    finite (``finite`` bool [S, W, R, trials] of the chunk starting at ``first_trial``)."""
    if finite.all():
        return
    bad = np.argwhere(~finite)
    s, w, r, t = (int(i) for i in bad[np.argmin(bad[:, 3])])
    raise NonFiniteError(
        f"non-finite Q-value update in learner {run_names[r]} (set {set_ids[s]}, "
        f"sweep value {w}) at trial {first_trial + t + 1}",
        run=r, set_id=int(set_ids[s]), sweep=w, trial=first_trial + t,
    )  # fmt: skip


def _joined(parts, n_sweep: int, n_sets: int, n_runs: int, dtype):
    """Chunks' outputs [S, W, R, n] -> [W, S, R, trials]."""
    if not parts:
        return np.zeros((n_sweep, n_sets, n_runs, 0), dtype)
    return np.concatenate(parts, axis=-1).transpose(1, 0, 2, 3)


def train(
    task,
    layers: Layers,
    tparams,
    lparams,
    learner_names: Sequence[str] | None = None,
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
      task: a task (:class:`jaxattn.trainer.protocol.Task`), e.g. ``CaptureTask()``.
      layers: the learner's nested meshes; the task's observation has ``layers.mesh.ndim``
        values.
      tparams: task params; every leaf has a leading sweep axis W (or none: one sweep value).
      lparams: learner params, leaves [W, L, ...] (one row per learner, named
        ``learner_names``); or [L, ...] (one sweep value); or the mapping name ->
        ``LearnerParams`` of :func:`jaxattn.core.learners.presets` (names default to its keys).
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
      options: kernel and compile choices (:class:`jaxattn.trainer.options.CompileOptions`); none of
        them changes a number.
      on_compile: called once the chunk is traced and lowered, just before XLA compiles it
        (the fused chunk's second program: its first compiles on a thread meanwhile). XLA's
        compile releases the interpreter, so work a caller starts on a thread here (its own
        imports, say) runs beside it instead of slowing the tracing.

    Rewards of any numeric dtype are cast to float32. Inputs the trainer cannot run are refused
    in one line naming the argument or field before anything compiles (:func:`check_sizes`,
    :func:`check_inputs`, :func:`check_tables`, :func:`check_host_memory`): learner and task
    params by the command's rules (:mod:`jaxattn.core.checks`).

    Returns a :class:`TrainResult`; ``success`` covers trials ``start_trial .. trials - 1``.
    """
    check_sizes(sets=sets, trials=trials, seed=seed, set_ids=set_ids, chunk=chunk,
                start_trial=start_trial, snapshot_trials=snapshot_trials)  # fmt: skip
    tparams, lparams, names = check_inputs(task, layers, tparams, lparams, learner_names)
    set_ids = list(range(sets)) if set_ids is None else list(set_ids)
    n_sweep, n_learners = (int(n) for n in lparams.epsilon.shape)
    chunk = max(1, min(chunk or 1000, trials - start_trial or 1))
    devices = list(devices) if devices is not None else jax.devices()
    place = Placement(devices, set_ids, n_sweep, n_learners, layers)
    trainer = chunk_runner(task, layers, chunk, backend, record_returns=record_returns,
                           platform=place.devices[0].platform, options=options)  # fmt: skip
    run_names = tuple(names) + trainer.reference_names
    check_host_memory(n_sweep=n_sweep, n_sets=sets, n_runs=len(run_names), n_learners=n_learners,
                      trials=trials - start_trial, layers=layers, record_returns=record_returns,
                      snapshots=len(set(snapshot_trials)))  # fmt: skip
    if tables is not None:
        tables = check_tables(tables, layers, n_sweep, sets, n_learners)
    chunks = schedule(start_trial, trials, chunk, snapshot_trials)
    given = None if tables is None else tuple(place.to_device(t) for t in tables)
    tparams = jax.tree.map(lambda x: place.put(np.asarray(x), replicated(place.shard)), tparams)
    lp = place.lparams(lparams)
    compiled = compile_chunk(trainer, place, lp, tparams, seed=seed, given=given, chunks=chunks,
                             trials=trials - start_trial, options=options,
                             on_compile=on_compile)  # fmt: skip
    dev_tables = compiled.tables
    snapshots: dict[int, tuple] = {}
    if start_trial in snapshot_trials:
        snapshots[start_trial] = place.to_host(dev_tables)
    outs, rets = [], []
    host_tables = functools.cache(lambda t=dev_tables: place.to_host(t))
    t0 = time.perf_counter()
    for done, n in chunks:
        # the two programs' next draws, dispatched before this chunk's outputs are read
        ahead = {"next_trial0": done + n} if compiled.two and done + n < trials else {}
        dev_tables, per_trial = compiled.run(
            dev_tables, compiled.keys, np.int32(done), np.int32(n), lp, tparams, **ahead
        )
        ours = {k: distributed.gather(v)[: len(set_ids), ..., :n] for k, v in per_trial.items()}
        check_finite(ours["finite"], run_names, set_ids, done)
        outs.append(ours["success"])
        if record_returns:
            rets.append(ours["returns"])
        host_tables = functools.cache(lambda t=dev_tables: place.to_host(t))  # copied once
        if on_chunk is not None:
            success = lambda o=tuple(outs): np.concatenate(o, -1).transpose(1, 0, 2, 3)  # noqa: E731
            on_chunk(Progress(trial=done + n, tables=host_tables, success=success))
        if done + n in snapshot_trials:  # every snapshot trial in the run ends a chunk
            snapshots[done + n] = host_tables()
    jax.block_until_ready(dev_tables)
    run_s = time.perf_counter() - t0
    shape = (n_sweep, len(set_ids), len(run_names))
    return TrainResult(
        success=_joined(outs, *shape, bool),
        tables=host_tables(),
        snapshots=snapshots,
        run_names=run_names,
        compile_s=compiled.compile_s,
        run_s=run_s,
        platform=place.devices[0].platform,
        device=f"{place.n_dev} x {place.devices[0].device_kind}"
        + (f" ({jax.process_count()} processes)" if jax.process_count() > 1 else ""),
        chunk_backend="pallas" if isinstance(trainer, chunk_pallas.PallasChunk) else "xla",
        returns=_joined(rets, *shape, np.float32) if record_returns else None,
    )
