r"""The guided robot's behaviour: IR avoidance (Table IV) with priority, else a force field.

Avoidance (Table IV, paper), with the four IR readings FL, FR, RL, RR (detected = reading below
the IR range) and checked in this order:

1. FL and FR         -> turn in place, left or right at random (one sign drawn per primitive);
2. RL and RR         -> move forward;
3. right only        -> turn left   (FR or RR detected, neither FL nor RL);
4. left only         -> turn right  (FL or RL detected, neither FR nor RR);
5. anything else     -> follow the force field (also for diagonal pairs such as FL + RR).

Force field (ours to choose, docs/spec.md §3; plotted by ``experiments/show_guiding.py``). With
``p`` the guided robot's centre, ``q`` the guiding robot's centre, ``c = (0, 0)`` the field centre
and ``d`` the distance from ``p`` to the guiding robot's hull:

* far, ``d >= near_radius`` (0.15 m, paper): flow to the centre,

  .. math:: F(p) = v_\mathrm{home}\,\frac{c - p}{\max(\lVert c - p\rVert,\ \rho)}

  (speed ``v_home`` = 0.05 m/s, slowing linearly inside ``rho`` = 0.1 m of the centre);
* near, ``d < near_radius``: flee from the guiding robot along a direction turned by an angle
  that depends on where the guided robot is,

  .. math:: F(p, q) = v_\mathrm{flee}\,R\big(\varphi(p)\big)\,\frac{p - q}{\lVert p - q\rVert},
     \qquad \varphi(p) = \varphi_\max\,\mathrm{clip}(x_p / s,\,-1,\,1),

  with ``R`` the counter-clockwise rotation, ``v_flee`` = 0.15 m/s, ``phi_max`` = pi/4 and
  ``s`` = 0.4 m. This is the hidden rule: pushed "up" (+y, toward the cage) the guided robot
  veers toward the field's centre line from either side (left of it turned clockwise, right of
  it counter-clockwise); pushed "down" it veers away from it. The same relative position of the
  two robots thus gives motions up to ``2 phi_max`` = 90 deg apart in different places.

A field vector becomes a differential-drive command by steering at the field's direction:
``w = clip(k_turn * e, -w_max, w_max)`` and ``v = |F| max(cos e, 0)`` with ``e`` the heading error.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
from flax import struct

from jaxattn.tasks.guiding.sensing import point_segment_distance, unit, wrap_angle

__all__ = [
    "GuidedParams",
    "avoidance",
    "force_field",
    "field_command",
    "guided_command",
    "guide_hull_distance",
]


@struct.dataclass
class GuidedParams:
    """The guided robot's behaviour parameters (all chosen, except ``near_radius``: paper)."""

    near_radius: float = 0.15  # m, paper
    v_home: float = 0.05  # m/s, speed of the flow to the centre
    home_slow_radius: float = 0.1  # m
    v_flee: float = 0.15  # m/s
    flee_max_angle: float = math.pi / 4  # rad
    flee_angle_scale: float = 0.4  # m
    v_avoid: float = 0.1  # m/s, "move forward" of the both-rear rule
    w_avoid: float = 1.5  # rad/s, the turning rules
    k_turn: float = 3.0  # 1/s, heading gain when following the field
    w_max: float = 1.5  # rad/s
    ir_range: float = 0.10  # m, from the hull surface


def guide_hull_distance(
    other_xy: jax.Array, guide_xy: jax.Array, guide_yaw: jax.Array, half: float, radius: float
) -> jax.Array:
    """Distance from the guided robot's centre to the guiding robot's hull (capsule)."""
    axis = half * unit(guide_yaw)
    return point_segment_distance(other_xy, guide_xy - axis, guide_xy + axis) - radius


def force_field(
    other_xy: jax.Array, guide_xy: jax.Array, near: jax.Array, params: GuidedParams
) -> jax.Array:
    """The field vector (2,) in m/s at ``other_xy``; ``near`` selects the flee field."""
    to_centre = -other_xy
    dist = jnp.linalg.norm(to_centre)
    home = params.v_home * to_centre / jnp.maximum(dist, params.home_slow_radius)
    away = other_xy - guide_xy
    away = away / jnp.maximum(jnp.linalg.norm(away), 1e-6)
    phi = params.flee_max_angle * jnp.clip(other_xy[0] / params.flee_angle_scale, -1.0, 1.0)
    c, s = jnp.cos(phi), jnp.sin(phi)
    flee = params.v_flee * jnp.array([c * away[0] - s * away[1], s * away[0] + c * away[1]])
    return jnp.where(near, flee, home)


def field_command(field: jax.Array, yaw: jax.Array, params: GuidedParams) -> jax.Array:
    """(v, w) that steers a robot with heading ``yaw`` along ``field``."""
    speed = jnp.linalg.norm(field)
    err = wrap_angle(jnp.arctan2(field[1], field[0]) - yaw)
    err = jnp.where(speed > 1e-6, err, 0.0)
    w = jnp.clip(params.k_turn * err, -params.w_max, params.w_max)
    v = speed * jnp.maximum(jnp.cos(err), 0.0)
    return jnp.stack([v, w])


def avoidance(
    detected: jax.Array, turn_sign: jax.Array, params: GuidedParams
) -> tuple[jax.Array, jax.Array]:
    """Table IV. ``detected`` is bool (4,) for FL, FR, RL, RR; returns (active, (v, w))."""
    fl, fr, rl, rr = detected[0], detected[1], detected[2], detected[3]
    left, right = fl | rl, fr | rr
    both_front = fl & fr
    both_rear = rl & rr & ~both_front
    right_only = right & ~left & ~both_front & ~both_rear
    left_only = left & ~right & ~both_front & ~both_rear
    w = params.w_avoid
    v = jnp.where(both_rear, params.v_avoid, 0.0)
    omega = jnp.where(
        both_front, turn_sign * w, jnp.where(right_only, w, jnp.where(left_only, -w, 0.0))
    )
    active = both_front | both_rear | right_only | left_only
    return active, jnp.stack([v, omega])


def guided_command(
    ir: jax.Array,
    other_xy: jax.Array,
    other_yaw: jax.Array,
    guide_xy: jax.Array,
    guide_yaw: jax.Array,
    turn_sign: jax.Array,
    params: GuidedParams,
    hull_half: float,
    hull_radius: float,
) -> jax.Array:
    """The guided robot's (v, w): avoidance if any rule fires, else the force field."""
    active, avoid_cmd = avoidance(ir < params.ir_range, turn_sign, params)
    near = guide_hull_distance(other_xy, guide_xy, guide_yaw, hull_half, hull_radius)
    near = near < params.near_radius
    field = force_field(other_xy, guide_xy, near, params)
    return jnp.where(active, avoid_cmd, field_command(field, other_yaw, params))
