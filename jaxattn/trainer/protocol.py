"""The task protocol: what :func:`jaxattn.trainer.train.train` needs of a task, as code.

A task is a plain object whose methods are pure, jittable, single-run functions (the trainer
vmaps them; a task never batches). ``State`` and ``Params`` may be any pytree (a
``flax.struct`` dataclass, a NamedTuple, a dict of arrays); ``Params`` leaves are traced, so a
sweep is a batch of params. The randomness of a trial is drawn in one call
(:meth:`Task.draw_trial`) and consumed by the ``*_from_noise`` methods, so that the trainer can
key every draw by (set, trial) and a run's numbers do not depend on the batch.

An episode ends where ``done`` is True or after ``max_steps`` steps (a time limit, treated as
terminal). Every library task conforms: :class:`jaxattn.tasks.capture.CaptureTask`, the gymnax
adapter :class:`jaxattn.tasks.gymnax_task.GymnaxTask` and the guiding arena's
:class:`jaxattn.tasks.guiding.task.GuidingTask`. :class:`KernelTask` is the narrower protocol
of a task the fused GPU kernel (:mod:`jaxattn.trainer.chunk_pallas`) can run: the capture task.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any, Protocol, runtime_checkable

import jax

Array = jax.Array
State = Any  # any pytree
Params = Any  # any pytree; its leaves are traced (a sweep is a batch of them)
Noise = Any  # any pytree of arrays


@runtime_checkable
class Task(Protocol):
    """A task the trainer can run (:func:`jaxattn.trainer.train.train`).

    Attributes:
      mesh: the :class:`jaxattn.core.mesh.StateMesh` over every observation dimension.
      layer_dims: for each of its layers, how many leading observation dimensions it sees
        (``tuple[int, ...]``, strictly increasing, the last ``mesh.ndim``): with ``mesh`` and
        ``n_actions``, the task's :class:`jaxattn.core.learners.Layers` (``Layers.of(task)``).
      n_actions: the number of discrete actions, ``int``.
      max_steps: the most steps an episode lasts (its time limit), ``int``.
      references: name -> policy ``(state, params) -> int32 []``: fixed policies that act
        without learning beside the learners (an empty mapping if there are none).

    Optional: ``param_rules``, a mapping from a ``Params`` leaf's dotted name (``"sigma2"``)
    to the :class:`jaxattn.core.checks.Rule` its values keep; the trainer checks every other
    leaf for a finite number float32 holds (an integer leaf: one int32 holds) before it
    compiles (:func:`jaxattn.trainer.train.check_task_params`).
    """

    mesh: Any
    layer_dims: tuple[int, ...]
    n_actions: int
    max_steps: int
    references: Mapping[str, Callable[[State, Params], Array]]

    def draw_trial(self, key: Array, params: Params) -> tuple[Noise, Noise]:
        """A trial's randomness from one key: ``(reset_noise, step_noise)``; every leaf of
        ``step_noise`` has a leading axis of ``max_steps`` (step k reads index k)."""
        ...

    def reset_from_noise(self, reset_noise: Noise, params: Params) -> State:
        """The state at the start of a trial."""
        ...

    def step_from_noise(
        self, state: State, action: Array, noise: Noise, params: Params
    ) -> tuple[State, Array, Array, Array]:
        """One step with action ``int32 []`` and one step's noise:
        ``(state, reward, done, success)``. ``reward`` is a number ``[]`` (float32, or any
        numeric dtype, cast to float32 by the trainer); ``done`` and ``success`` are bool
        ``[]``; ``success`` counts once in an episode, at any step."""
        ...

    def observe(self, state: State, params: Params) -> Array:
        """The observation the learner sees, float32 ``[mesh.ndim]``: one value for every
        dimension of the mesh of the learner's layers (:class:`jaxattn.core.learners.Layers`)."""
        ...


@runtime_checkable
class KernelTask(Task, Protocol):
    """A task the fused kernel can run: :class:`Task`, elementwise over a vector of runs.

    Its methods are called with every state and noise leaf a vector of runs instead of a
    scalar, so the state's leaves, the reset noise's leaves and the step noise's leaves past
    their ``max_steps`` axis are scalars, and the task has no ``decides``.
    """

    def features(self, state: State, params: Params) -> tuple[Array, ...]:
        """The observation as a tuple of ``mesh.ndim`` scalars (``observe`` is their stack)."""
        ...


TASK_MEMBERS = (
    "mesh",
    "layer_dims",
    "n_actions",
    "max_steps",
    "references",
    "draw_trial",
    "reset_from_noise",
    "step_from_noise",
    "observe",
)
CALLABLES = ("draw_trial", "reset_from_noise", "step_from_noise", "observe")


def missing(task, members: tuple[str, ...] = TASK_MEMBERS) -> str | None:
    """The first member of the protocol that ``task`` lacks (or has but cannot call), or None."""
    for name in members:
        value = getattr(task, name, None)
        if value is None or (name in CALLABLES + ("features",) and not callable(value)):
            return name
    return None


def check_task(task, where: str = "train") -> None:
    """Refuse, in one line naming the missing member, a ``task`` that is not a :class:`Task`."""
    name = missing(task)
    if name is not None:
        kind = "method" if name in CALLABLES else "attribute"
        raise TypeError(
            f"{where}: task {type(task).__name__} has no {kind} {name!r} of the task protocol "
            f"(jaxattn.trainer.protocol.Task: {', '.join(TASK_MEMBERS)})"
        )
