"""Evaluation: trained tables played without learning, on trials no training run draws.

:func:`evaluate` plays given tables (any :func:`jaxattn.trainer.train.train` result's, or any of
the same layout) on fresh trials of the same sets, by default greedily (epsilon = 0) with
learning off (alpha = 0), for any task of the task protocol (:class:`jaxattn.trainer.protocol.Task`)
and either chunk path. It *is* :func:`~jaxattn.trainer.train.train`, started from the given tables
at trial :data:`EVAL_TRIAL0`, so a played trial follows every rule of the algorithm
(:mod:`jaxattn.core.algorithm`): greedy ties are still broken at random, a task's actions that
last several steps still last them, and alpha = 0 adds exactly 0 to every entry (the tables come
back bit for bit).

**Which trials.** Every draw of the trainer is keyed by ``(seed, set id, stream, trial)``
(:mod:`jaxattn.core.draws`). An evaluation plays trials ``EVAL_TRIAL0 + e``, e = 0 .. trials - 1,
of the given sets: ``EVAL_TRIAL0`` = 2**30 is above every trial a training run reaches (a run's
trials are at most 10**8, ``RunConfig.trials``), so no evaluation trial is a training trial, and
every learner of a set meets the same evaluation trials (common random numbers: paired
differences between learners, or between tables of one learner, are paired on the trials).

**One learner or many.** The trainer keys a learner's choice uniforms by its position in the
batch. An evaluation therefore plays every (sweep value, learner) as a sweep value of its own
with one learner, so that every played table draws the same choice uniforms (those of learner 0)
and a learner's result is the same alone or beside any others (tested). The task's references
are played separately, once per sweep value (``references=True``, or
:func:`evaluate_references` alone), beside one learner with zero tables whose result is
dropped.

**Measures.** ``measures`` maps a name to a per-step quantity
``f(state, action, next_state, reward, done, success, params) -> number``, summed over each
trial's steps (those before its end, as the return is). With learning off the reward enters no
table, so a trial played with the measure in the reward's place is the same trial bit for bit:
each measure is one more play of every table, in the same compiled call (the returns of those
plays are the measure). A task's own parameters can be varied the same way: the sweep axis of
``tparams`` is evaluated like any other.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from jaxattn.core import checks
from jaxattn.core.draws import set_keys, task_draws
from jaxattn.core.errors import ConfigError
from jaxattn.core.learners import Layers, LearnerParams
from jaxattn.trainer import protocol
from jaxattn.trainer.options import DEFAULT, CompileOptions
from jaxattn.trainer.train import (
    NonFiniteError,
    Progress,
    RunsByName,
    TrainResult,
    check_inputs,
    check_tables,
    train,
)

EVAL_TRIAL0 = checks.EVAL_TRIAL0  # the first evaluation trial; training runs stay below it
_LAST_TRIAL = checks.TRIAL_END - 1  # trial indices are int32


def evaluation_trials(trials: int, trial0: int = EVAL_TRIAL0) -> range:
    """The trial indices an evaluation of ``trials`` trials plays (their draws' trial key)."""
    return range(trial0, trial0 + trials)


@dataclass
class Evaluation(RunsByName):
    """What :func:`evaluate` returns (host NumPy arrays).

    success: bool [W, S, R, trials], R the learners then (``references=True``) the task's
      references, named ``run_names``; trial e is trial ``trial0 + e`` of its set.
    returns: float32 like ``success``, each trial's return (``record_returns`` or measures).
    measures: name -> float32 like ``success``, each trial's sum of that measure.
    tables: the learners' tables after the evaluation, [W, S, L, cells_k, A] per layer: the
      given ones bit for bit with learning off.

    By name: :meth:`success_of`, :meth:`per_set` (each set's success over every evaluation
    trial), :meth:`final_success` (its mean over sets), :meth:`measure_of`.
    """

    success: np.ndarray
    run_names: tuple[str, ...]
    trial0: int
    tables: tuple
    returns: np.ndarray | None = None
    measures: dict[str, np.ndarray] = field(default_factory=dict)
    compile_s: float = 0.0
    run_s: float = 0.0
    _kind = "evaluation"
    device: str = ""
    chunk_backend: str = "xla"

    def per_set(self, name: str) -> np.ndarray:
        """``name``'s success rate of each set over every evaluation trial, float64 [W, S]
        (learning is off, so every trial plays the same policy: no window)."""
        s = self.success_of(name)
        return s.sum(axis=-1, dtype=np.float64) / s.shape[-1]

    def final_success(self, name: str) -> np.ndarray:
        """``name``'s success rate per sweep value, float64 [W]: :meth:`per_set`'s mean over
        sets."""
        return self.per_set(name).mean(axis=1)

    def returns_of(self, name: str) -> np.ndarray:
        """``name``'s per-trial returns, float32 [W, S, trials]."""
        if self.returns is None:
            raise KeyError("no returns: evaluate with record_returns=True")
        return self.returns[:, :, self._index(name)]

    def measure_of(self, measure: str, name: str) -> np.ndarray:
        """``name``'s per-trial sum of ``measure``, float32 [W, S, trials]."""
        return self.measures[measure][:, :, self._index(name)]


class _Played:
    """``task`` as an evaluation plays it: with its references or without, and, with
    ``measures``, each play's reward replaced by one of them. Without measures the task's
    params pass unchanged (the fused kernel can run it); with them the params are
    ``{"task": params, "measure": int32}`` (0: the reward itself, m: measure m)."""

    def __init__(self, task, references: bool, measures: tuple[Callable, ...] = ()):
        self._task = task
        self._measures = tuple(measures)
        refs = dict(task.references) if references else {}
        if self._measures:
            refs = {n: functools.partial(_on_task_params, f) for n, f in refs.items()}
            decides = getattr(task, "decides", None)
            if decides is not None:
                self.decides = functools.partial(_on_task_params, decides)
        self.references = refs
        # the task's rules, on its params wherever they sit in the played params
        rules = dict(getattr(task, "param_rules", None) or {})
        self.param_rules = {f"task.{k}": r for k, r in rules.items()} if self._measures else rules

    def __getattr__(self, name):  # everything else is the task's
        if name.startswith("__") or (name == "features" and self._measures):
            raise AttributeError(name)
        return getattr(self._task, name)

    def _tp(self, params):
        return params["task"] if self._measures else params

    def draw_trial(self, key, params):
        return self._task.draw_trial(key, self._tp(params))

    def reset_from_noise(self, reset_noise, params):
        return self._task.reset_from_noise(reset_noise, self._tp(params))

    def observe(self, state, params):
        return self._task.observe(state, self._tp(params))

    def step_from_noise(self, state, action, noise, params):
        tp = self._tp(params)
        new, reward, done, success = self._task.step_from_noise(state, action, noise, tp)
        if not self._measures:
            return new, reward, done, success
        reward = jnp.asarray(reward, jnp.float32)
        values = [reward] + [
            jnp.asarray(f(state, action, new, reward, done, success, tp), jnp.float32)
            for f in self._measures
        ]
        return new, jnp.stack(values)[params["measure"]], done, success


def _on_task_params(fn, state, params):
    return fn(state, params["task"])


def _played_params(lparams, epsilon: float | None, learning: bool):
    """Learner params [W, L] as played: epsilon replaced (None: kept), alpha 0 without
    learning."""
    lp = jax.tree.map(np.asarray, lparams)
    if epsilon is not None:
        why = checks.UNIT.problem(_number(epsilon))
        if why is not None:
            raise ConfigError("evaluate: epsilon", epsilon, f"{why} or None")
        lp = lp._replace(epsilon=np.full_like(lp.epsilon, epsilon, np.float32))
    if not learning:
        lp = lp._replace(alpha=np.zeros_like(lp.alpha))
    return lp


def _number(x):
    """A NumPy or JAX scalar as the Python number it holds; anything else as it is."""
    return x.item() if hasattr(x, "item") and np.ndim(x) == 0 else x


def _renamed(err: NonFiniteError, name_of, trial0: int) -> NonFiniteError:
    """``err`` of a played slot, in the words of what was played: ``name_of(slot index, run
    index)`` -> ``(learner, sweep value, what else)``, the trial counted from ``trial0``."""
    learner, w, extra = name_of(err.sweep, err.run)
    e = err.trial - trial0
    return NonFiniteError(
        f"non-finite Q-value update in learner {learner} (set {err.set_id}, sweep value {w}"
        f"{extra}) at evaluation trial {e + 1} (trial index {err.trial})",
        run=err.run, set_id=err.set_id, sweep=w, trial=err.trial,
    )  # fmt: skip


def _slots(x, n_sweep: int, n_learners: int, copies: int):
    """[W, L, ...] -> [copies * W * L, 1, ...]: every (copy, sweep value, learner) a sweep
    value of its own with one learner, copy outermost."""
    x = np.asarray(x).reshape((n_sweep * n_learners, 1) + np.shape(x)[2:])
    return np.concatenate([x] * copies) if copies > 1 else x


def _slot_tables(t, copies: int):
    """Tables [W, S, L, cells, A] -> [copies * W * L, S, 1, cells, A] (:func:`_slots`' order)."""
    n_sweep, n_sets, n_learners = t.shape[:3]
    x = np.moveaxis(t, 2, 1).reshape((n_sweep * n_learners, n_sets, 1) + t.shape[3:])
    return np.concatenate([x] * copies) if copies > 1 else x


def _unslot(x, copies: int, n_sweep: int, n_learners: int):
    """[copies * W * L, S, 1, ...] -> [copies, W, S, L, ...]."""
    x = x.reshape((copies, n_sweep, n_learners) + x.shape[1:2] + x.shape[3:])
    return np.moveaxis(x, 2, 3)


def evaluate(
    task,
    layers: Layers,
    tparams,
    tables,
    lparams,
    learner_names: Sequence[str] | None = None,
    *,
    sets: int,
    trials: int,
    seed: int = 0,
    set_ids: Sequence[int] | None = None,
    epsilon: float | None = 0.0,
    learning: bool = False,
    references: bool = False,
    record_returns: bool = False,
    measures: Mapping[str, Callable] | None = None,
    trial0: int = EVAL_TRIAL0,
    chunk: int | None = None,
    devices: Sequence[Any] | None = None,
    backend: str = "auto",
    options: CompileOptions = DEFAULT,
    on_chunk: Callable[[Progress], None] | None = None,
) -> Evaluation:
    """Play ``tables`` on ``trials`` evaluation trials of every set (see the module docstring).

    Args:
      task, layers, tparams, lparams, learner_names: as :func:`jaxattn.trainer.train.train`
        takes them (``tparams`` leaves [W, ...], ``lparams`` [W, L, ...], or without the W
        axis, or the mapping of :func:`jaxattn.core.learners.presets`).
      tables: tuple over layers of float32 [W, S, L, cells_k, A] (``TrainResult.tables``).
      sets, set_ids, seed: the sets, as they were trained (``set_ids`` default ``range(sets)``).
      trials: evaluation trials per set, ``trial0 .. trial0 + trials - 1``.
      epsilon: every learner's exploration rate while evaluated (default 0: greedy, ties broken
        at random); None keeps each learner's own.
      learning: False (default): alpha = 0, the tables stay as they are.
      references: also play the task's references on the same trials (their names follow the
        learners' in ``run_names``).
      record_returns: also return each trial's return.
      measures: name -> ``f(state, action, next_state, reward, done, success, params)``, a
        per-step number summed over each trial (learning off only; one more play each).
      chunk, devices, backend, options, on_chunk: as for ``train`` (``on_chunk``'s trial
        counts evaluation trials).

    Returns an :class:`Evaluation`.
    """
    tparams, lparams, names = check_inputs(task, layers, tparams, lparams, learner_names)
    n_sweep, n_learners = (int(n) for n in lparams.epsilon.shape)
    set_ids = list(range(sets)) if set_ids is None else list(set_ids)
    tables = check_tables(tables, layers, n_sweep, len(set_ids), n_learners, "evaluate")
    measures = dict(measures or {})
    if learning and measures:
        raise ValueError("evaluate: measures need learning off (the reward is replaced)")
    copies = 1 + len(measures)
    lp = _played_params(lparams, epsilon, learning)
    common = _common(trials, trial0, seed, set_ids, record_returns or bool(measures), chunk,
                     devices, backend, options, on_chunk)  # fmt: skip
    played = _Played(task, references=False, measures=tuple(measures.values()))

    def name_of(slot, run):  # slots: (copy, sweep value, learner), copy outermost
        copy, w, i = np.unravel_index(slot, (copies, n_sweep, n_learners))
        extra = f", measure {list(measures)[copy - 1]}" if copy else ""
        return names[i], int(w), extra

    try:
        result = train(
            played, layers, _slot_tparams(tparams, n_learners, copies),
            jax.tree.map(lambda x: _slots(x, n_sweep, n_learners, copies), lp), ("played",),
            tables=tuple(_slot_tables(t, copies) for t in tables), **common,
        )  # fmt: skip
    except NonFiniteError as err:
        raise _renamed(err, name_of, trial0) from None
    success = _unslot(result.success, copies, n_sweep, n_learners)[0]
    returns = None
    if result.returns is not None:
        returns = _unslot(result.returns, copies, n_sweep, n_learners)
    out_tables = tuple(
        _unslot(t[: n_sweep * n_learners], 1, n_sweep, n_learners)[0] for t in result.tables
    )
    run_names = tuple(names)
    compile_s, run_s = result.compile_s, result.run_s
    if references and task.references:
        ref = _references(task, layers, tparams, measures, common)
        run_names += ref.run_names
        success = np.concatenate([success, ref.success], 2)
        if returns is not None:
            returns = np.concatenate([returns, ref.all_returns], 3)
        compile_s, run_s = compile_s + ref.compile_s, run_s + ref.run_s
    return Evaluation(
        success=success,
        run_names=run_names,
        trial0=trial0,
        tables=out_tables,
        returns=None if returns is None or not record_returns else returns[0],
        measures={m: returns[1 + i] for i, m in enumerate(measures)},
        compile_s=compile_s,
        run_s=run_s,
        device=result.device,
        chunk_backend=result.chunk_backend,
    )


def _common(trials, trial0, seed, set_ids, record_returns, chunk, devices, backend, options,
            on_chunk) -> dict:  # fmt: skip
    """``train``'s arguments of an evaluation, its trial range checked."""
    checks.Rule(lo=0, hi=_LAST_TRIAL, integer=True).check("evaluate: trial0", checks.whole(trial0))
    last = _LAST_TRIAL - trial0 + 1
    checks.Rule(
        lo=1, hi=last, integer=True,
        text=f"must be an integer in [1, {last}]: trials trial0={trial0} .. trial0 + trials - 1 "
        f"must lie in 0 .. {_LAST_TRIAL} (trial indices are int32)",
    ).check("evaluate: trials", checks.whole(trials))  # fmt: skip
    return dict(
        sets=len(set_ids), trials=trial0 + trials, start_trial=trial0, seed=seed,
        set_ids=set_ids, chunk=chunk, devices=devices, backend=backend, options=options,
        record_returns=record_returns,
        on_chunk=None if on_chunk is None else _shifted(on_chunk, trial0),
    )  # fmt: skip


def _slot_tparams(tparams, n_per_sweep: int, copies: int):
    """Task params [W] -> [copies * W * n_per_sweep] (:func:`_slots`' order), with each copy's
    measure index when there are measures (``copies`` > 1)."""
    tp = jax.tree.map(lambda x: np.repeat(np.asarray(x), n_per_sweep, axis=0), tparams)
    if copies == 1:
        return tp
    n = jax.tree.leaves(tp)[0].shape[0]
    return {"task": jax.tree.map(lambda x: np.concatenate([x] * copies), tp),
            "measure": np.repeat(np.arange(copies, dtype=np.int32), n)}  # fmt: skip


@dataclass
class _Refs:
    success: np.ndarray  # [W, S, P, trials]
    all_returns: np.ndarray | None  # [copies, W, S, P, trials]
    run_names: tuple
    compile_s: float
    run_s: float
    device: str
    chunk_backend: str


def _references(task, layers: Layers, tparams, measures: dict, common: dict) -> _Refs:
    """The task's references on the evaluation trials: one sweep value per (copy, sweep
    value), beside one learner with zero tables that neither explores nor learns (its result
    is dropped)."""
    n_sweep = int(np.shape(jax.tree.leaves(tparams)[0])[0])
    copies = 1 + len(measures)
    k = layers.n_layers
    none = LearnerParams(alpha=np.zeros((n_sweep, 1, k), np.float32),
                         lam=np.ones((n_sweep, 1, k), np.float32),
                         epsilon=np.zeros((n_sweep, 1), np.float32),
                         gamma=np.ones((n_sweep, 1), np.float32),
                         bias=np.zeros((n_sweep, 1), np.float32))  # fmt: skip
    zeros = tuple(np.zeros((copies * n_sweep, common["sets"], 1, size, layers.n_actions),
                           np.float32) for size in layers.sizes)  # fmt: skip
    played = _Played(task, references=True, measures=tuple(measures.values()))
    lps = jax.tree.map(lambda x: _slots(x, n_sweep, 1, copies), none)

    def name_of(slot, run):  # slots: (copy, sweep value); run 0 the zero-table learner
        copy, w = np.unravel_index(slot, (copies, n_sweep))
        extra = f", measure {list(measures)[copy - 1]}" if copy else ""
        refs = ("the zero-table learner beside the references",) + tuple(task.references)
        return refs[run], int(w), extra

    try:
        r = train(played, layers, _slot_tparams(tparams, 1, copies), lps, ("none",),
                  tables=zeros, **common)  # fmt: skip
    except NonFiniteError as err:
        raise _renamed(err, name_of, common["start_trial"]) from None
    shape = (copies, n_sweep) + r.success.shape[1:]  # [copies, W, S, 1 + P, trials]
    return _Refs(
        success=r.success.reshape(shape)[0, :, :, 1:],
        all_returns=None if r.returns is None else r.returns.reshape(shape)[:, :, :, 1:],
        run_names=r.run_names[1:], compile_s=r.compile_s, run_s=r.run_s, device=r.device,
        chunk_backend=r.chunk_backend,
    )  # fmt: skip


def evaluate_references(
    task,
    layers: Layers,
    tparams,
    *,
    sets: int,
    trials: int,
    seed: int = 0,
    set_ids: Sequence[int] | None = None,
    record_returns: bool = False,
    measures: Mapping[str, Callable] | None = None,
    trial0: int = EVAL_TRIAL0,
    chunk: int | None = None,
    devices: Sequence[Any] | None = None,
    backend: str = "auto",
    options: CompileOptions = DEFAULT,
    on_chunk: Callable[[Progress], None] | None = None,
) -> Evaluation:
    """The task's references alone on the evaluation trials: what ``evaluate(...,
    references=True)`` adds to its learners, with the same arguments; ``tparams`` leaves
    [W, ...] (all scalar: one sweep value). ``Evaluation.tables`` is empty."""
    protocol.check_task(task, "evaluate_references")
    if not task.references:
        raise ValueError(f"evaluate_references: task {type(task).__name__} has no references")
    leaves = jax.tree.leaves(tparams)
    if leaves and all(np.ndim(x) == 0 for x in leaves):
        tparams = jax.tree.map(lambda x: np.asarray(x)[None], tparams)
    set_ids = list(range(sets)) if set_ids is None else list(set_ids)
    measures = dict(measures or {})
    common = _common(trials, trial0, seed, set_ids, record_returns or bool(measures), chunk,
                     devices, backend, options, on_chunk)  # fmt: skip
    ref = _references(task, layers, tparams, measures, common)
    returns = ref.all_returns
    return Evaluation(
        success=ref.success,
        run_names=ref.run_names,
        trial0=trial0,
        tables=(),
        returns=None if returns is None or not record_returns else returns[0],
        measures={m: returns[1 + i] for i, m in enumerate(measures)},
        compile_s=ref.compile_s,
        run_s=ref.run_s,
        device=ref.device,
        chunk_backend=ref.chunk_backend,
    )


def _shifted(on_chunk, trial0: int):
    """``on_chunk`` seeing the evaluation trials done (not the trial index)."""

    def call(p: Progress):
        on_chunk(Progress(trial=p.trial - trial0, tables=p.tables, success=p.success))

    return call


def evaluate_result(
    result: TrainResult,
    task,
    layers: Layers,
    tparams,
    lparams,
    *,
    trials: int,
    seed: int,
    set_ids: Sequence[int] | None = None,
    learners: Sequence[str] | None = None,
    **kwargs,
) -> Evaluation:
    """:func:`evaluate` of a :func:`~jaxattn.trainer.train.train` result's final tables:
    ``task``, ``layers``, ``tparams``, ``lparams``, ``seed`` and ``set_ids`` as ``train`` got
    them; ``learners`` (default: all) names the learners to play. ``kwargs`` go to
    :func:`evaluate` (``epsilon``, ``references``, ...)."""
    n_learners = result.tables[0].shape[2]
    names = tuple(result.run_names[:n_learners])
    tparams, lparams, names = check_inputs(task, layers, tparams, lparams, names)
    keep = list(range(n_learners)) if learners is None else [names.index(n) for n in learners]
    if result.success.shape[-1] > kwargs.get("trial0", EVAL_TRIAL0):
        raise ValueError("evaluate_result: the run's trials reach the evaluation trials")
    n_sets = result.success.shape[1]
    return evaluate(
        task, layers, tparams, tuple(t[:, :, keep] for t in result.tables),
        jax.tree.map(lambda x: np.asarray(x)[:, keep], lparams), [names[i] for i in keep],
        sets=n_sets, set_ids=set_ids, trials=trials, seed=seed, **kwargs,
    )  # fmt: skip


def start_states(task, tparams, *, seed: int, set_ids: Sequence[int], trials: int,
                 trial0: int = EVAL_TRIAL0):  # fmt: skip
    """The task's state at the start of each evaluation trial, leaves [S, trials, ...], for
    ``tparams`` without a sweep axis: the states every run of a set starts those trials in."""

    @jax.jit
    def states(keys, tp, first):
        def one(key, trial):
            reset, _ = task_draws(task, key, trial, tp)
            return task.reset_from_noise(reset, tp)

        ts = first + jnp.arange(trials, dtype=jnp.int32)
        return jax.vmap(lambda k: jax.vmap(lambda t: one(k, t))(ts))(keys)

    out = states(set_keys(seed, list(set_ids)), tparams, np.int32(trial0))
    return jax.tree.map(np.asarray, out)
