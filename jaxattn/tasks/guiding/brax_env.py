"""The guiding task as a ``brax.envs.Env``, registered as ``'jaxattn_guiding'``.

Importing this module registers the environment, so that ``brax.envs.get_environment`` /
``brax.envs.create('jaxattn_guiding', ...)`` and brax's wrappers (``VmapWrapper``,
``EpisodeWrapper``, ``AutoResetWrapper``) and trainers run on it:

    import jaxattn.tasks.guiding.brax_env  # noqa: F401  (registers)
    env = brax.envs.create("jaxattn_guiding", episode_length=100, batch_size=8)

One brax step is one primitive. The whole ``GuidingState`` is the brax ``pipeline_state`` (so
``AutoResetWrapper`` restores all of it); the step's random key lives in ``info["rng"]`` and is
split at every step. An action is either an integer primitive index or a vector of
``N_ACTIONS`` scores whose argmax is taken (brax's trainers emit vectors).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from brax import envs
from brax.envs.base import Env, State

from jaxattn.tasks.guiding.env import GuidingParams, observe, reset, step
from jaxattn.tasks.guiding.primitives import N_ACTIONS

__all__ = ["GuidingBraxEnv", "ENV_NAME", "register"]

ENV_NAME = "jaxattn_guiding"
_METRICS = ("success", "overlap", "truncated")


class GuidingBraxEnv(Env):
    """brax view of ``jaxattn.tasks.guiding``; ``params`` defaults to ``GuidingParams()``."""

    def __init__(self, params: GuidingParams | None = None, **kwargs):
        del kwargs  # brax.envs.create passes its own keywords through
        self._params = GuidingParams() if params is None else params

    @property
    def params(self) -> GuidingParams:
        return self._params

    def reset(self, rng: jax.Array) -> State:
        k_reset, k_next = jax.random.split(rng)
        s = reset(k_reset, self._params)
        obs = observe(s, self._params)
        zero = jnp.zeros((), jnp.float32)
        return State(
            pipeline_state=s,
            obs=obs,
            reward=zero,
            done=zero,
            metrics={name: zero for name in _METRICS},
            info={"rng": k_next, "target_image_x": obs[1]},
        )

    def step(self, state: State, action: jax.Array) -> State:
        action = jnp.asarray(action)
        if action.ndim > 0:
            action = jnp.argmax(action, axis=-1)
        k_step, k_next = jax.random.split(state.info["rng"])
        s, obs, reward, done, info = step(k_step, state.pipeline_state, action, self._params)
        # keep the metrics wrappers added (brax's EvalWrapper adds "reward"), as brax's envs do
        metrics = dict(state.metrics)
        metrics.update({name: info[name].astype(jnp.float32) for name in _METRICS})
        new_info = dict(state.info)
        new_info.update(rng=k_next, target_image_x=info["target_image_x"])
        return state.replace(
            pipeline_state=s,
            obs=obs,
            reward=reward,
            done=done.astype(jnp.float32),
            metrics=metrics,
            info=new_info,
        )

    @property
    def observation_size(self) -> int:
        return 7

    @property
    def action_size(self) -> int:
        return N_ACTIONS

    @property
    def backend(self) -> str:
        return "mjx"


def register() -> None:
    envs.register_environment(ENV_NAME, GuidingBraxEnv)


register()
