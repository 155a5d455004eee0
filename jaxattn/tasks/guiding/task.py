"""The guiding arena as a learning task for the trainer (paper §IV.A, docs/spec.md §3).

:class:`GuidingTask` adapts :mod:`jaxattn.tasks.guiding` (one ``step`` = one primitive of
Table III) to the trainer's task protocol (see :mod:`jaxattn.trainer.train`), and adds the paper's
layer-2 input:

* **Layer 1** is the 7 features of Table II (neck yaw; the guided robot's image centre and
  heading (cos, sin); the cage's image centre and its two edges), each in [0, 1] or -1 "not
  detected". :func:`table2_mesh` gives "not detected" its own bin per feature: a feature with
  ``n`` bins over [0, 1] gets the range [-1/n, 1] in ``n + 1`` cells, so -1 clips into cell 0
  and [0, 1] spreads over cells 1..n.
* **Layer 2** adds Ẏ: the guided robot cannot be measured moving, so (paper §IV.A.2) an estimator
  pre-learned from random primitives predicts its next image position ỹ. The prediction is read
  at (layer-1 cell now, the action the guiding robot took last) — what would happen if it kept
  doing what it did (chosen; the paper's Fig. 1 feeds the estimator the previous action a).
  Where the estimator never saw that (cell, action), or the guided robot is not in view, Ẏ is
  the current image centre ("no change").

An episode is one trial; it ends on success (reward 10) or at the arena's time limit. The
learner acts once per primitive. The trainer steps every run by one segment (1 s) of the arena's
asynchronous API (:func:`jaxattn.tasks.guiding.async_step_with_noise`), so each run takes its next
decision when its own primitive ends (the trainer's ``decides``) instead of every run waiting
for the batch's longest primitive; ``max_steps`` is the most segments an episode can last.
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp
from flax import struct

from jaxattn.core import checks
from jaxattn.core import defaults as D
from jaxattn.core import estimator as E
from jaxattn.core.mesh import StateMesh, cell_index
from jaxattn.tasks import guiding as G
from jaxattn.tasks.guiding.env import make_template
from jaxattn.tasks.guiding.model import QPOS
from jaxattn.tasks.guiding.sensing import wrap_angle

# Bins over [0, 1] of each Table II feature (0 bins: the feature is always detected) and of
# the estimator's prediction, each plus one for "not detected" (docs/spec.md §3)
FEATURE_BINS = dict(D.GUIDING_FEATURE_BINS)
ALWAYS_DETECTED = ("neck_yaw",)
YDOT_BINS = D.GUIDING_YDOT_BINS


def feature_range(name: str, bins: int) -> tuple[float, float, int]:
    """(low, high, cells) of one feature's mesh dimension."""
    if name in ALWAYS_DETECTED:
        return 0.0, 1.0, bins
    return -1.0 / bins, 1.0, bins + 1


def table2_mesh(
    feature_bins: dict[str, int] = FEATURE_BINS, ydot_bins: int = YDOT_BINS
) -> StateMesh:
    """The mesh over the 7 Table II features followed by the estimator's prediction."""
    dims = [feature_range(n, feature_bins[n]) for n in G.OBSERVATION_NAMES]
    dims.append(feature_range("predicted_image_x", ydot_bins))
    low, high, cells = zip(*dims, strict=True)
    return StateMesh(
        tuple(low), tuple(high), tuple(cells), G.OBSERVATION_NAMES + ("predicted_image_x",)
    )


@struct.dataclass
class GuidingTaskParams:
    """Traced params: the arena's and the estimator's fixed cell outputs [cells1, A] (NaN where
    the estimator never saw a sample)."""

    env: G.GuidingParams
    estimator: jnp.ndarray


@struct.dataclass
class GuidingTaskState:
    env: G.AsyncState  # the arena and the primitive it is running
    prev_action: jnp.ndarray  # int32, the last primitive started; A0 (stay) at the start


@dataclass(frozen=True)
class GuidingTask:
    """Static configuration of the guiding learning task."""

    mesh: StateMesh = table2_mesh()
    time_limit: float = D.GUIDING_TIME_LIMIT  # s, equal to the env params' (checked in params())
    name: str = "guiding"

    n_actions = G.N_ACTIONS
    # the estimator's table is NaN where it never saw a sample; every other leaf is finite
    param_rules = {"estimator": checks.Rule(nan=True)}
    layer_dims = (len(G.OBSERVATION_NAMES), len(G.OBSERVATION_NAMES) + 1)

    @property
    def references(self):
        """Runs that never learn (the random baseline is a learner preset: epsilon = 1,
        alpha = 0): ``scripted`` guides on the true poses, the ceiling of Fig. 8."""
        return {"scripted": scripted_policy}

    @property
    def max_steps(self) -> int:
        return G.max_segments(G.GuidingParams(time_limit=self.time_limit))

    @property
    def layer1_mesh(self) -> StateMesh:
        return self.mesh.prefix(self.layer_dims[0])

    def params(self, estimator_table, env: G.GuidingParams | None = None) -> GuidingTaskParams:
        env = env or G.GuidingParams(time_limit=self.time_limit)
        if abs(float(env.time_limit) - self.time_limit) > 1e-6:
            raise ValueError("GuidingTask.time_limit must equal the env params' time_limit")
        if G.max_segments(env) != self.max_steps:
            raise ValueError("the env params' durations or control period change the segments")
        make_template(env)
        return GuidingTaskParams(env=env, estimator=jnp.asarray(estimator_table, jnp.float32))

    # -- the trainer's protocol ---------------------------------------------------------------

    def draw_trial(self, key, params: GuidingTaskParams):
        k_reset, k_steps = jax.random.split(key)
        signs = jax.vmap(G.draw_noise)(jax.random.split(k_steps, self.max_steps))
        return jax.random.key_data(k_reset), signs

    def reset_from_noise(self, reset_noise, params: GuidingTaskParams) -> GuidingTaskState:
        env = G.async_reset(jax.random.wrap_key_data(reset_noise), params.env)
        return GuidingTaskState(env=env, prev_action=jnp.int32(0))

    def decides(self, state: GuidingTaskState, params: GuidingTaskParams) -> jnp.ndarray:
        return G.decides(state.env)

    def step_from_noise(self, state: GuidingTaskState, action, noise, params: GuidingTaskParams):
        new, reward, done, info = self.step_with_info(state, action, noise, params)
        return new, reward, done, info["success"] & info["ended"]

    def step_with_info(self, state: GuidingTaskState, action, noise, params: GuidingTaskParams):
        """``step_from_noise`` with the arena's ``info`` (see ``G.async_step_with_noise``) in
        place of the success flag: ``(state, reward, done, info)``."""
        env, _, reward, done, info = G.async_step_with_noise(noise, state.env, action, params.env)
        prev = jnp.where(info["decided"], jnp.asarray(action, jnp.int32), state.prev_action)
        return GuidingTaskState(env=env, prev_action=prev), reward, done, info

    def observe(self, state: GuidingTaskState, params: GuidingTaskParams) -> jnp.ndarray:
        """The 7 Table II features and the estimator's prediction Ẏ: float32 [8]."""
        obs = G.observe(state.env.env, params.env)
        cell = cell_index(self.layer1_mesh, obs)
        current = obs[1]  # the guided robot's image centre (-1 when not in view)
        predicted = E.predict(params.estimator, cell, state.prev_action, current)
        ydot = jnp.where(current < 0, current, predicted)
        return jnp.concatenate([obs, ydot[None]]).astype(jnp.float32)


# -- the scripted reference ----------------------------------------------------------------------

SCRIPTED_TOLERANCE = 0.6  # rad: how far from "behind the guided robot" it orbits (chosen)


def scripted_action(state: G.GuidingState, params: G.GuidingParams) -> jnp.ndarray:
    """A hand-written guiding policy on the true poses (a demonstration, not a learner): search
    (A5) while the guided robot is out of sight; orbit it (A3 counter-clockwise / A2 clockwise)
    until the guiding robot is within ``SCRIPTED_TOLERANCE`` of the side of the guided robot
    away from the cage; then move toward it (A1), pushing it into the cage. int32 ()."""
    view = G.camera(state, params)
    q = state.data.qpos
    guide, other = (
        q[QPOS["guide_x"] : QPOS["guide_y"] + 1],
        q[QPOS["other_x"] : QPOS["other_y"] + 1],
    )
    cage = jnp.asarray(params.geometry.cage_centre, jnp.float32)
    a_guide = jnp.arctan2(guide[1] - other[1], guide[0] - other[0])
    a_behind = jnp.arctan2(other[1] - cage[1], other[0] - cage[0])
    diff = wrap_angle(a_behind - a_guide)
    orbit = jnp.where(diff > 0, 3, 2)
    action = jnp.where(jnp.abs(diff) > SCRIPTED_TOLERANCE, orbit, 1)
    return jnp.where(view.other_visible, action, 5).astype(jnp.int32)


def scripted_policy(state: GuidingTaskState, params: GuidingTaskParams) -> jnp.ndarray:
    """:func:`scripted_action` as a reference policy of the trainer."""
    return scripted_action(state.env.env, params.env)


# -- estimator pre-learning (paper §IV.A.2) -----------------------------------------------------


def _tree_where(c, a, b):
    return jax.tree.map(lambda x, y: jnp.where(c, x, y), a, b)


def random_primitives(task: GuidingTask, env: G.GuidingParams, key, worlds: int, segments: int):
    """Uniformly random primitives in ``worlds`` vmapped worlds for ``segments`` segments (1 s
    each) of the asynchronous API, as one ``lax.scan``; each world starts its next primitive
    when its last one ends, and a new episode when an episode ends.

    Returns per-segment arrays ``[segments, worlds]``; ``valid`` marks the segments in which a
    primitive ended, and there ``cell`` (layer-1 cell when it started), ``action`` and
    ``before`` / ``after`` (the guided robot's image centre when it started and ended, -1 if not
    in view) describe it.
    """
    k0, k_run = jax.random.split(key)
    state = jax.vmap(G.async_reset, (0, None))(jax.random.split(k0, worlds), env)
    mesh1 = task.layer1_mesh

    def one(carry, key):
        state, cell, before = carry
        k_act, k_noise, k_reset = jax.random.split(key, 3)
        obs = G.observe(state.env, env)
        starts = G.decides(state)
        cell = jnp.where(starts, cell_index(mesh1, obs), cell)
        before = jnp.where(starts, obs[1], before)
        action = jax.random.randint(k_act, (), 0, task.n_actions)
        noise = G.draw_noise(k_noise)
        new, obs1, _, done, info = G.async_step_with_noise(noise, state, action, env)
        sample = {
            "valid": info["ended"],
            "cell": cell,
            "action": new.run.action,
            "before": before,
            "after": obs1[1],
        }
        new = _tree_where(done, G.async_reset(k_reset, env), new)
        return (new, cell, before), sample

    def body(carry, key):
        return jax.vmap(one)(carry, jax.random.split(key, worlds))

    carry = (state, jnp.zeros(worlds, jnp.int32), jnp.zeros(worlds, jnp.float32))
    _, samples = jax.lax.scan(body, carry, jax.random.split(k_run, segments))
    return samples


def fit_estimator(task: GuidingTask, samples) -> E.Estimator:
    """Cell averages of the next image position over the primitives (``valid`` samples) after
    which the guided robot was in view."""
    flat = jax.tree.map(lambda x: x.reshape(-1), samples)
    est = E.init(task.layer1_mesh.size, task.n_actions)
    keep = flat["valid"] & (flat["after"] >= 0)
    return E.add(est, flat["cell"], flat["action"], flat["after"], keep)


def estimator_quality(table, samples) -> dict:
    """Mean absolute error of the estimator's prediction of the next image position against the
    "no change" prediction, over held-out primitives (``valid`` samples) where the guided robot
    was in view before and after (and, for ``covered_*``, the estimator had seen the cell and
    action). Each mean is rounded once from the exact sum of its float32 errors, so it is the
    same number whatever the order of the samples or of a machine's reduction."""
    import math

    import numpy as np

    def mean(errors):
        return math.fsum(errors.astype(np.float64).tolist()) / errors.size if errors.size else None

    s = {k: np.asarray(v).reshape(-1) for k, v in samples.items()}
    table = np.asarray(table)
    keep = s["valid"] & (s["before"] >= 0) & (s["after"] >= 0)
    pred = table[s["cell"], s["action"]]
    covered = keep & ~np.isnan(pred)
    pred = np.where(np.isnan(pred), s["before"], pred)
    err_est = np.abs(pred - s["after"])  # float32, as the arena computes its positions
    err_none = np.abs(s["before"] - s["after"])
    return {
        "samples": int(keep.sum()),
        "estimator_mae": mean(err_est[keep]),
        "no_change_mae": mean(err_none[keep]),
        "covered_fraction": float(covered.sum() / max(keep.sum(), 1)),
        "covered_estimator_mae": mean(err_est[covered]),
        "covered_no_change_mae": mean(err_none[covered]),
    }
