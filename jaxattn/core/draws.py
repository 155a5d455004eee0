"""The trainer's random numbers, written once for both ways of running a chunk.

Every draw is keyed by ``(set id, stream, trial index)`` with :func:`jax.random.fold_in`
(``set_key = fold_in(key(seed), set_id)``), so a run's numbers depend on its set, learner and
trial only, never on how many runs share the batch or how the run is chunked:

  * stream 0, the task: ``fold_in(fold_in(set_key, 0), trial)`` draws the trial's task noise
    (``task.draw_trial``). Every learner and every reference of a set meets the *same* agent
    (common random numbers), so differences between learners are not noise between agents.
  * stream 1 + l, learner l's action choices: one uniform per step.

The XLA path (:mod:`jaxattn.trainer.chunk_xla`) draws one trial at a time inside its scan; the fused
kernel (:mod:`jaxattn.trainer.chunk_pallas`) draws a whole chunk before the kernel starts and
passes it in. Both call :func:`trial_draws`, so their numbers are the same.
"""

from __future__ import annotations

from collections.abc import Sequence

import jax
import jax.numpy as jnp

TASK_STREAM = 0


def set_keys(seed: int, set_ids: Sequence[int]):
    """One key per set: ``fold_in(key(seed), set_id)``."""
    root = jax.random.key(seed)
    return jax.vmap(lambda i: jax.random.fold_in(root, i))(jnp.asarray(set_ids, jnp.uint32))


def task_draws(task, set_key, trial, tparams):
    """The task noise of one trial of one set (shared by all its runs)."""
    key = jax.random.fold_in(jax.random.fold_in(set_key, TASK_STREAM), trial)
    return task.draw_trial(key, tparams)


def choice_uniforms(task, set_key, learner, trial):
    """Learner ``learner``'s uniforms for one trial: float32 [max_steps], one per decision."""
    key = jax.random.fold_in(jax.random.fold_in(set_key, 1 + learner), trial)
    return jax.random.uniform(key, (task.max_steps,))


def trial_draws(task, set_keys, trial, tparams, n_learners: int):
    """Every draw of one trial for a batch of sets.

    Args: ``set_keys`` [S]; ``tparams`` leaves [W]; ``trial`` a traced int.
    Returns ``(reset_noise, step_noise, uniforms)``: the task's reset noise with leaves
    [S, W, ...], its step noise with leaves [S, W, max_steps, ...], and the learners' choice
    uniforms float32 [S, n_learners, max_steps].
    """
    draw = lambda key, tp: task_draws(task, key, trial, tp)  # noqa: E731
    reset_noise, step_noise = jax.vmap(jax.vmap(draw, (None, 0)), (0, None))(set_keys, tparams)
    choice = lambda key, learner: choice_uniforms(task, key, learner, trial)  # noqa: E731
    uniforms = jax.vmap(jax.vmap(choice, (None, 0)), (0, None))(set_keys, jnp.arange(n_learners))
    return reset_noise, step_noise, uniforms


def chunk_draws(task, set_keys, trial0, chunk: int, tparams, n_learners: int):
    """:func:`trial_draws` of trials ``trial0 .. trial0 + chunk - 1``, stacked on a leading axis."""
    trials = trial0 + jnp.arange(chunk, dtype=jnp.int32)
    return jax.vmap(lambda t: trial_draws(task, set_keys, t, tparams, n_learners))(trials)
