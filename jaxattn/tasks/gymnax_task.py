"""Any gymnax environment with discrete actions and a box observation, as a trainer task.

:class:`GymnaxTask` adapts a `gymnax <https://github.com/RobertTLange/gymnax>`_ environment to the
trainer's task protocol (see :mod:`jaxattn.trainer.chunk_xla`), so that the paper's learners (§II,
eqs. 4-5) run on it unchanged:

* **Noise.** A trial's randomness is gymnax's own PRNG keys: :meth:`GymnaxTask.draw_trial` splits
  the trainer's per-trial task key into one reset key and one key per step, and hands them over
  as raw ``uint32`` key data (so the trainer's bulk draws stay plain arrays). Step ``k`` passes
  its key to the environment exactly as ``env.step(key, ...)`` would (split into a step key and
  a reset key, the step key to ``step_env``), so a trial equals gymnax's ``step`` on the same
  keys, observation for observation (tested). The keys come from the trainer's ``(set, trial)``
  keys, so a run stays the same alone or in any batch.
* **Ends.** An episode ends on gymnax's ``terminated`` or at its time limit
  (``max_steps_in_episode``, gymnax's ``truncated``); the trainer treats both as terminal
  (docs/spec.md §1: ``delta = r - Q``). gymnax's auto-reset is not used: the trainer resets
  every run at the start of each trial.
* **Success** of an episode is ``terminated`` (a goal reached: MountainCar, Acrobot) or, with
  ``success_on="time_limit"``, reaching the time limit without terminating (CartPole survives).
* **Layers.** ``order`` lists the observation entries in mesh order, so that layer 1's
  dimensions come first (positions) and layer 2 adds the rest (velocities): ``layer_dims`` as in
  :class:`jaxattn.core.learners.Layers`.

gymnax tasks run on the XLA path only (``run.backend`` ``auto`` picks it: the task has no
``features``): their step functions build and index small arrays per run (``jnp.array([...])``
observations, Acrobot's Runge-Kutta state vector and torque table), which are not elementwise
over a vector of runs, so the fused Pallas kernel (:mod:`jaxattn.trainer.chunk_pallas`) cannot
take them.

This module does not import gymnax (which imports matplotlib at import time); the caller passes
an environment object (see :mod:`jaxattn.tasks.classic_control`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from jaxattn.core.mesh import StateMesh

SUCCESS_RULES = ("terminated", "time_limit")


@struct.dataclass
class GymnaxTaskState:
    """One run's state: gymnax's ``EnvState`` and the observation it last returned."""

    env: Any  # the environment's EnvState (its own leaves, canonical dtypes)
    obs: jnp.ndarray  # float32 [obs_dim], as gymnax returned it (not reordered)


def _canonical(tree):
    """Leaves as non-weak float32 / int32 / bool arrays, so that a ``lax.scan`` carry keeps one
    type whether a leaf came from ``reset_env`` (Python ints) or from ``step_env``."""

    def fix(x):
        x = jnp.asarray(x)
        if jnp.issubdtype(x.dtype, jnp.floating):
            return x.astype(jnp.float32)
        if jnp.issubdtype(x.dtype, jnp.integer):
            return x.astype(jnp.int32)
        return x.astype(x.dtype)

    return jax.tree.map(fix, tree)


@dataclass(frozen=True)
class GymnaxTask:
    """Static description of a gymnax environment as a trainer task.

    Attributes:
      env: the gymnax ``Environment`` object (discrete actions, box observation).
      mesh: the learner's mesh over the reordered observation ``obs[order]``.
      order: observation indices in mesh order (layer 1's dimensions first).
      layer_dims: leading mesh dimensions each layer sees (e.g. ``(1, 2)``).
      max_steps: the environment's time limit, ``max_steps_in_episode`` (checked in
        :meth:`params`).
      success_on: ``"terminated"`` or ``"time_limit"`` (see the module docstring).
      name: a label for files and figures.
    """

    env: Any
    mesh: StateMesh
    order: tuple[int, ...]
    layer_dims: tuple[int, ...]
    max_steps: int
    success_on: str = "terminated"
    name: str = "gymnax"

    def __post_init__(self):
        if self.success_on not in SUCCESS_RULES:
            raise ValueError(f"success_on = {self.success_on!r}: must be one of {SUCCESS_RULES}")
        if len(self.order) != self.mesh.ndim:
            raise ValueError(f"order {self.order} must name one observation entry per mesh dim")
        if self.layer_dims[-1] != self.mesh.ndim:
            raise ValueError(f"layer_dims {self.layer_dims} must end at mesh.ndim")
        if int(self.max_steps) != self.max_steps or self.max_steps < 1:
            raise ValueError(f"max_steps = {self.max_steps}: must be an integer >= 1")

    @property
    def n_actions(self) -> int:
        return int(self.env.num_actions)

    @property
    def references(self):
        return {}

    def params(self, env_params=None):
        """The environment's params as traced arrays (``env.default_params`` by default), after
        checking that the action space is discrete, the observation a box with an entry for
        every index of ``order``, and the time limit ``max_steps``."""
        from gymnax.environments import spaces  # gymnax imports matplotlib: not at import time

        env_params = self.env.default_params if env_params is None else env_params
        if not isinstance(self.env.action_space(env_params), spaces.Discrete):
            raise ValueError(f"{self.name}: the action space must be discrete")
        obs_space = self.env.observation_space(env_params)
        if not isinstance(obs_space, spaces.Box) or len(obs_space.shape) != 1:
            raise ValueError(f"{self.name}: the observation space must be a 1-D box")
        if sorted(self.order) != sorted(set(self.order)) or not all(
            0 <= i < obs_space.shape[0] for i in self.order
        ):
            raise ValueError(
                f"{self.name}: order {self.order} must be distinct indices in "
                f"[0, {obs_space.shape[0]})"
            )
        if int(env_params.max_steps_in_episode) != self.max_steps:
            raise ValueError(
                f"{self.name}: max_steps = {self.max_steps} must equal the env params' "
                f"max_steps_in_episode = {int(env_params.max_steps_in_episode)}"
            )
        return _canonical(env_params)

    # -- the trainer's protocol ---------------------------------------------------------------

    def draw_trial(self, key, params):
        """``(reset key data uint32 [2], step key data uint32 [max_steps, 2])``."""
        k_reset, k_steps = jax.random.split(key)
        steps = jax.random.split(k_steps, self.max_steps)
        return jax.random.key_data(k_reset), jax.random.key_data(steps)

    def reset_from_noise(self, reset_noise, params) -> GymnaxTaskState:
        obs, env_state = self.env.reset_env(jax.random.wrap_key_data(reset_noise), params)
        return GymnaxTaskState(env=_canonical(env_state), obs=jnp.asarray(obs, jnp.float32))

    def step_from_noise(self, state: GymnaxTaskState, action, noise, params):
        """One gymnax step with the key ``noise``; ``(state, reward, done, success)``."""
        key_step, _ = jax.random.split(jax.random.wrap_key_data(noise))  # as gymnax's step
        obs, env_state, reward, terminated, _ = self.env.step_env(
            key_step, state.env, jnp.asarray(action, jnp.int32), params
        )
        env_state = _canonical(env_state)
        terminated = jnp.asarray(terminated, bool)
        truncated = jnp.asarray(self.env.is_truncated(env_state, params), bool)
        success = terminated if self.success_on == "terminated" else truncated & ~terminated
        new = GymnaxTaskState(env=env_state, obs=jnp.asarray(obs, jnp.float32))
        return new, jnp.asarray(reward, jnp.float32), terminated | truncated, success

    def observe(self, state: GymnaxTaskState, params) -> jnp.ndarray:
        """The observation in mesh order: float32 [mesh.ndim]."""
        return state.obs[jnp.asarray(self.order)]
