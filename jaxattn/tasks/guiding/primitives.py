"""The guiding robot's action primitives A0-A7 (Table III) as closed-loop controllers.

Each primitive maps what the robot knows at a control tick to a differential-drive command
``(v, w)`` and a neck target; ``env.step`` holds that command for ``control_substeps`` physics
steps and repeats until the primitive's duration is over. "Target" is the guided robot. The
robot steers on what it has seen: its estimate of the target's position is the true position
whenever the camera sees the target and the last seen position otherwise. The cage never
moves, so its position is a known constant.

| index | s | motion (Table III, paper) | controller (chosen) |
| --- | --- | --- | --- |
| A0 | 1 | stay | v = w = 0, neck held |
| A1 | 1 | move toward the target | steer at it, ``v_max`` slowing to 0 at ``stop_distance`` |
| A2 | 2 | turn clockwise around it | orbit the target clockwise at the start radius |
| A3 | 2 | turn counterclockwise around it | the same, counter-clockwise |
| A4 | 1 | move away from it | face it and reverse at ``v_back`` |
| A5 | 1 | search for the target | neck to the remembered bearing; body turns until seen |
| A6 | 5 | move away from the cage | steer away from the cage centre until ``escape_distance`` |
| A7 | 1 | search for the cage | neck to the cage; body turns until the cage is in view |

The neck tracks the target (its estimate) in A1-A4 and A6, points at what is searched for in
A5 and A7, and holds in A0. The body's turning direction in a search is fixed at the start of
the primitive (toward the side where the searched object was last seen) so the sweep cannot
dither.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
from flax import struct

from jaxattn.tasks.guiding.model import ArenaGeometry
from jaxattn.tasks.guiding.sensing import CameraView, Poses, bearing, camera_pose, wrap_angle

__all__ = [
    "PRIMITIVES",
    "DURATIONS",
    "N_ACTIONS",
    "GuideParams",
    "PrimitiveStart",
    "primitive_start",
    "guide_command",
]

PRIMITIVES = (
    "stay",
    "toward_target",
    "clockwise_around_target",
    "counterclockwise_around_target",
    "away_from_target",
    "search_target",
    "away_from_cage",
    "search_cage",
)
DURATIONS = (1.0, 1.0, 2.0, 2.0, 1.0, 1.0, 5.0, 1.0)  # seconds, Table III (paper)
N_ACTIONS = len(PRIMITIVES)


@struct.dataclass
class GuideParams:
    """Gains and speeds of the guiding robot's controllers (all chosen)."""

    v_max: float = 0.2  # m/s
    w_max: float = 2.0  # rad/s
    k_turn: float = 4.0  # 1/s, heading gain
    stop_distance: float = 0.2  # m, A1 stops at this centre distance to the target
    slow_band: float = 0.1  # m, A1 slows linearly over this band before stopping
    v_orbit: float = 0.15  # m/s
    orbit_min_radius: float = 0.3  # m
    k_radius: float = 2.0  # rad/m, radial correction of the orbit
    v_back: float = 0.15  # m/s
    w_search: float = 1.5  # rad/s
    escape_distance: float = 0.9  # m from the cage centre


class PrimitiveStart(NamedTuple):
    """What a primitive fixes when it starts. Shapes: ()."""

    orbit_radius: jax.Array
    target_sign: jax.Array  # +1: the target was last seen on the left
    cage_sign: jax.Array


def _sign(x: jax.Array) -> jax.Array:
    return jnp.where(x >= 0, 1.0, -1.0)


def primitive_start(
    p: Poses, target_est: jax.Array, cage_xy: jax.Array, params: GuideParams
) -> PrimitiveStart:
    return PrimitiveStart(
        orbit_radius=jnp.maximum(jnp.linalg.norm(target_est - p.guide_xy), params.orbit_min_radius),
        target_sign=_sign(bearing(p.guide_xy, p.guide_yaw, target_est)),
        cage_sign=_sign(bearing(p.guide_xy, p.guide_yaw, cage_xy)),
    )


def _steer(err: jax.Array, speed: jax.Array, params: GuideParams) -> tuple[jax.Array, jax.Array]:
    w = jnp.clip(params.k_turn * err, -params.w_max, params.w_max)
    return speed * jnp.maximum(jnp.cos(err), 0.0), w


def guide_command(
    action: jax.Array,
    p: Poses,
    view: CameraView,
    target_est: jax.Array,
    neck_cmd: jax.Array,
    start: PrimitiveStart,
    cage_xy: jax.Array,
    params: GuideParams,
    geometry: ArenaGeometry,
) -> jax.Array:
    """(v, w, neck target) of primitive ``action`` (int32 scalar) at one control tick."""
    lim = geometry.neck_limit
    xy, yaw = p.guide_xy, p.guide_yaw
    eye, _ = camera_pose(p, geometry)
    to_target = target_est - xy
    dist = jnp.linalg.norm(to_target)
    e_target = bearing(xy, yaw, target_est)
    neck_target = jnp.clip(bearing(eye, yaw, target_est), -lim, lim)
    neck_cage = jnp.clip(bearing(eye, yaw, cage_xy), -lim, lim)
    zero = jnp.zeros(())

    def stay():
        return zero, zero, neck_cmd

    def toward():
        slow = jnp.clip((dist - params.stop_distance) / params.slow_band, 0.0, 1.0)
        v, w = _steer(e_target, params.v_max * slow, params)
        return v, w, neck_target

    def orbit(direction):  # +1 counter-clockwise, -1 clockwise
        def f():
            out = xy - target_est
            beta = jnp.arctan2(out[1], out[0])
            delta = jnp.clip(
                params.k_radius * (dist - start.orbit_radius), -math.pi / 4, math.pi / 4
            )
            heading = beta + direction * (math.pi / 2 + delta)
            v, w = _steer(wrap_angle(heading - yaw), params.v_orbit, params)
            return v, w, neck_target

        return f

    def away():
        v, w = _steer(e_target, params.v_back, params)
        return -v, w, neck_target

    def search_target():
        w = jnp.where(view.other_visible, 0.0, start.target_sign * params.w_search)
        return zero, w, neck_target

    def away_from_cage():
        out = xy - cage_xy
        go = jnp.linalg.norm(out) < params.escape_distance
        err = wrap_angle(jnp.arctan2(out[1], out[0]) - yaw)
        v, w = _steer(err, params.v_max, params)
        return jnp.where(go, v, 0.0), jnp.where(go, w, 0.0), neck_target

    def search_cage():
        w = jnp.where(view.cage_visible, 0.0, start.cage_sign * params.w_search)
        return zero, w, neck_cage

    branches = [stay, toward, orbit(-1.0), orbit(1.0), away, search_target, away_from_cage,
                search_cage]  # fmt: skip
    return jnp.stack(jax.lax.switch(action, branches))
