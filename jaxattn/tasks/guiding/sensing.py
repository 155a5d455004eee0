"""Exact 2-D sensing of the arena: the guiding robot's camera features and the guided robot's IR.

The world is planar (every geom sits at one height and every wall is vertical), so a camera
ray or an IR ray is a 2-D ray and an occlusion test is an exact segment test against the walls'
outlines: a cage wall is a capsule of radius ``wall_radius`` around its segment ("stadium" in
2-D), a robot hull a capsule of radius ``hull_radius``, and the field walls are the lines
``|x| = field_half`` and ``|y| = field_half``. This is what ``mjx.ray`` would compute on the same
geoms (``tests/test_guiding_sensing.py`` checks it against C ``mj_ray``), at a fraction of the
cost.

Camera (Table I, paper): 2 rad horizontal field of view, 64 px. A point at bearing ``b`` from the
camera axis (positive to the left) is in view when ``|b| < fov_half`` (1 rad) and lands at the
pinhole image position ``u = 0.5 - 0.5 tan(b) / tan(fov_half)`` (0 = left edge, 1 = right edge),
quantised to the centre of its pixel, ``(floor(64 u) + 0.5) / 64``.

Visibility rules (chosen, the paper's colour blobs reduced to points):
- the guided robot is seen when its centre is in view and the line of sight to it crosses no cage
  wall (robots never hide anything: they are lower than the walls);
- the cage's centre (its "weight centre") is seen when in view (a cage cannot hide itself);
- each of the cage's two vertical front edges (the open ends of its side walls) is seen when in
  view and the line of sight crosses neither of the two other cage walls.

All functions work on one world; vmap them for many.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxattn.tasks.guiding.model import GEOMETRY, QPOS, ArenaGeometry

__all__ = [
    "Poses",
    "poses_from_qpos",
    "camera_pose",
    "wrap_angle",
    "unit",
    "bearing",
    "image_position",
    "ray_stadium",
    "ray_field",
    "point_segment_distance",
    "line_of_sight_clear",
    "CameraView",
    "camera_view",
    "observation_vector",
    "IR_ANGLES",
    "ir_sensors",
    "cage_wall_array",
    "NOT_SEEN",
]

NOT_SEEN = -1.0
# Front-left, front-right, rear-left, rear-right: each ray leaves the hull at 30 deg from the
# body's long side ("30 degrees from side parallel", Table I), pointing outward.
IR_ANGLES = np.array([np.pi / 6, -np.pi / 6, np.pi - np.pi / 6, -(np.pi - np.pi / 6)], np.float32)


class Poses(NamedTuple):
    """Planar poses read from ``qpos``. Shapes: xy (2,), angles ()."""

    guide_xy: jax.Array
    guide_yaw: jax.Array
    neck: jax.Array
    other_xy: jax.Array
    other_yaw: jax.Array


def poses_from_qpos(qpos: jax.Array) -> Poses:
    return Poses(
        guide_xy=qpos[jnp.array([QPOS["guide_x"], QPOS["guide_y"]])],
        guide_yaw=qpos[QPOS["guide_yaw"]],
        neck=qpos[QPOS["neck"]],
        other_xy=qpos[jnp.array([QPOS["other_x"], QPOS["other_y"]])],
        other_yaw=qpos[QPOS["other_yaw"]],
    )


def wrap_angle(a: jax.Array) -> jax.Array:
    """Angle wrapped to [-pi, pi)."""
    return jnp.mod(a + jnp.pi, 2 * jnp.pi) - jnp.pi


def unit(angle: jax.Array) -> jax.Array:
    return jnp.stack([jnp.cos(angle), jnp.sin(angle)], axis=-1)


def camera_pose(p: Poses, geometry: ArenaGeometry = GEOMETRY) -> tuple[jax.Array, jax.Array]:
    """Camera position (2,) on the neck, ``head_forward`` ahead of the body centre, and its yaw."""
    xy = p.guide_xy + geometry.head_forward * unit(p.guide_yaw)
    return xy, p.guide_yaw + p.neck


def bearing(origin: jax.Array, yaw: jax.Array, point: jax.Array) -> jax.Array:
    """Angle of ``point`` seen from ``origin`` relative to the direction ``yaw`` (left > 0)."""
    d = point - origin
    return wrap_angle(jnp.arctan2(d[..., 1], d[..., 0]) - yaw)


def image_position(b: jax.Array, fov_half: float | jax.Array, pixels: int) -> jax.Array:
    """Quantised horizontal image position in (0, 1) of a bearing; -1 outside the view."""
    u = 0.5 - 0.5 * jnp.tan(jnp.clip(b, -fov_half, fov_half)) / jnp.tan(fov_half)
    pixel = jnp.clip(jnp.floor(u * pixels), 0, pixels - 1)
    return jnp.where(jnp.abs(b) < fov_half, (pixel + 0.5) / pixels, NOT_SEEN)


def point_segment_distance(p: jax.Array, a: jax.Array, b: jax.Array) -> jax.Array:
    ab = b - a
    lam = jnp.clip(jnp.dot(p - a, ab) / jnp.maximum(jnp.dot(ab, ab), 1e-12), 0.0, 1.0)
    return jnp.linalg.norm(p - (a + lam * ab))


def ray_stadium(
    origin: jax.Array, direction: jax.Array, a: jax.Array, b: jax.Array, radius
) -> jax.Array:
    """Distance along a unit-direction ray to the capsule (radius ``radius`` around segment ab).

    0 when the origin is inside, ``inf`` when the ray misses. Exact: the first crossing of the
    two end circles and the two flat sides.
    """
    inf = jnp.asarray(jnp.inf, origin.dtype)
    ts = []
    for c in (a, b):
        f = origin - c
        fd = jnp.dot(f, direction)
        disc = fd * fd - (jnp.dot(f, f) - radius * radius)
        t = -fd - jnp.sqrt(jnp.maximum(disc, 0.0))
        ts.append(jnp.where((disc >= 0) & (t >= 0), t, inf))
    ab = b - a
    length = jnp.linalg.norm(ab)
    u = ab / jnp.maximum(length, 1e-12)
    n = jnp.array([-u[1], u[0]])
    dn = jnp.dot(direction, n)
    on = jnp.dot(origin - a, n)
    safe_dn = jnp.where(jnp.abs(dn) > 1e-9, dn, 1.0)
    for side in (1.0, -1.0):
        t = (side * radius - on) / safe_dn
        lam = jnp.dot(origin + t * direction - a, u)
        ok = (jnp.abs(dn) > 1e-9) & (t >= 0) & (lam >= 0) & (lam <= length)
        ts.append(jnp.where(ok, t, inf))
    t = jnp.min(jnp.stack(ts))
    inside = point_segment_distance(origin, a, b) < radius
    return jnp.where(inside, 0.0, t)


def ray_field(origin: jax.Array, direction: jax.Array, half: float) -> jax.Array:
    """Distance along a unit ray from inside the field to the first of the four field walls."""
    safe = jnp.where(jnp.abs(direction) > 1e-9, direction, 1.0)
    t = (jnp.sign(safe) * half - origin) / safe
    t = jnp.where(jnp.abs(direction) > 1e-9, t, jnp.inf)
    return jnp.maximum(jnp.min(t), 0.0)


def cage_wall_array(geometry: ArenaGeometry = GEOMETRY) -> np.ndarray:
    """Cage walls as a (3, 2, 2) float32 array: (back, left, right) x (start, end) x (x, y)."""
    return np.asarray(geometry.cage_walls, np.float32)


def line_of_sight_clear(
    eye: jax.Array, point: jax.Array, walls: jax.Array, radius: float
) -> jax.Array:
    """True when the segment eye -> point crosses none of ``walls`` (shape (k, 2, 2))."""
    d = point - eye
    dist = jnp.linalg.norm(d)
    direction = d / jnp.maximum(dist, 1e-9)
    t = jax.vmap(lambda w: ray_stadium(eye, direction, w[0], w[1], radius))(walls)
    return jnp.all(t >= dist)


class CameraView(NamedTuple):
    """What the camera sees in one world (continuous bearings, flags and image positions)."""

    other_bearing: jax.Array  # () rad, from the camera axis
    other_visible: jax.Array  # () bool
    other_x: jax.Array  # () image position or -1
    other_heading: jax.Array  # () rad, guided robot's yaw relative to the line of sight
    cage_bearing: jax.Array
    cage_visible: jax.Array
    cage_x: jax.Array
    edge_x: jax.Array  # (2,) left-wall edge, right-wall edge; image position or -1
    overlap: jax.Array  # () bool: guided robot in front of the cage in the image
    success_seen: jax.Array  # () bool: guided robot inside the cage and seen


def camera_view(
    p: Poses,
    geometry: ArenaGeometry = GEOMETRY,
    fov_half: float | jax.Array = 1.0,
    pixels: int = 64,
) -> CameraView:
    eye, yaw = camera_pose(p, geometry)
    walls = jnp.asarray(cage_wall_array(geometry))
    r = geometry.wall_radius

    b_other = bearing(eye, yaw, p.other_xy)
    other_visible = (jnp.abs(b_other) < fov_half) & line_of_sight_clear(eye, p.other_xy, walls, r)
    other_x = jnp.where(other_visible, image_position(b_other, fov_half, pixels), NOT_SEEN)
    sight = p.other_xy - eye
    heading = wrap_angle(p.other_yaw - jnp.arctan2(sight[1], sight[0]))

    centre = jnp.asarray(geometry.cage_centre, jnp.float32)
    b_cage = bearing(eye, yaw, centre)
    cage_visible = jnp.abs(b_cage) < fov_half
    cage_x = image_position(b_cage, fov_half, pixels)

    edges = jnp.asarray(geometry.cage_edges, jnp.float32)
    # The left edge can be hidden by the back and right walls, the right edge by back and left.
    others = (walls[jnp.array([0, 2])], walls[jnp.array([0, 1])])
    edge_x = []
    for k in range(2):
        b_edge = bearing(eye, yaw, edges[k])
        seen = (jnp.abs(b_edge) < fov_half) & line_of_sight_clear(eye, edges[k], others[k], r)
        edge_x.append(jnp.where(seen, image_position(b_edge, fov_half, pixels), NOT_SEEN))

    # The cage's angular extent in the image: the bearings of its four wall ends.
    corners = walls.reshape(-1, 2)
    b_corners = bearing(eye, yaw, corners)
    overlap = other_visible & (b_other >= b_corners.min()) & (b_other <= b_corners.max())

    x_lo, x_hi, y_lo, y_hi = geometry.cage_interior
    ox, oy = p.other_xy[0], p.other_xy[1]
    inside = (ox > x_lo) & (ox < x_hi) & (oy > y_lo) & (oy < y_hi)
    return CameraView(
        other_bearing=b_other,
        other_visible=other_visible,
        other_x=other_x,
        other_heading=heading,
        cage_bearing=b_cage,
        cage_visible=cage_visible,
        cage_x=cage_x,
        edge_x=jnp.stack(edge_x),
        overlap=overlap,
        success_seen=inside & other_visible,
    )


def observation_vector(p: Poses, view: CameraView, geometry: ArenaGeometry = GEOMETRY) -> jax.Array:
    """The 7 features of Table II as float32: each in [0, 1], or -1 when not detected.

    0 neck yaw, (neck + limit) / (2 limit); 1 guided robot's image centre; 2, 3 its heading
    relative to the line of sight as (cos + 1) / 2 and (sin + 1) / 2 (0 = facing away from the
    camera); 4 cage's image centre; 5, 6 image positions of the cage's left and right edges.
    """
    lim = geometry.neck_limit
    neck = jnp.clip((p.neck + lim) / (2 * lim), 0.0, 1.0)
    seen = view.other_visible
    cos_f = jnp.where(seen, 0.5 * (jnp.cos(view.other_heading) + 1.0), NOT_SEEN)
    sin_f = jnp.where(seen, 0.5 * (jnp.sin(view.other_heading) + 1.0), NOT_SEEN)
    cage_x = jnp.where(view.cage_visible, view.cage_x, NOT_SEEN)
    return jnp.stack(
        [neck, view.other_x, cos_f, sin_f, cage_x, view.edge_x[0], view.edge_x[1]]
    ).astype(jnp.float32)


def ir_sensors(
    p: Poses, geometry: ArenaGeometry = GEOMETRY, ir_range: float | jax.Array = 0.10
) -> jax.Array:
    """The guided robot's four IR readings (FL, FR, RL, RR): distance to the first obstacle
    along each ray, capped at ``ir_range`` (a reading below ``ir_range`` is a detection).

    Each ray starts on the hull surface (at the end cap, where the outward direction of the ray
    meets it) and sees the field walls, the cage walls and the guiding robot's hull.
    """
    g = geometry
    yaw = p.other_yaw
    angles = yaw + jnp.asarray(IR_ANGLES)
    dirs = unit(angles)  # (4, 2)
    axis = unit(yaw)
    ends = jnp.array([1.0, 1.0, -1.0, -1.0])[:, None] * g.hull_half_segment * axis
    origins = p.other_xy + ends + g.hull_radius * dirs
    walls = jnp.asarray(cage_wall_array(g))
    guide_axis = g.hull_half_segment * unit(p.guide_yaw)
    ga, gb = p.guide_xy - guide_axis, p.guide_xy + guide_axis

    def one(o, d):
        t_field = ray_field(o, d, g.field_half)
        t_cage = jax.vmap(lambda w: ray_stadium(o, d, w[0], w[1], g.wall_radius))(walls).min()
        t_guide = ray_stadium(o, d, ga, gb, g.hull_radius)
        return jnp.minimum(jnp.minimum(t_field, t_cage), t_guide)

    return jnp.minimum(jax.vmap(one)(origins, dirs), ir_range)
