"""The guided robot: Table IV avoidance rules by priority, and the force field (docs/spec.md §3)."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxattn.tasks.guiding import guided, sensing
from jaxattn.tasks.guiding.model import GEOMETRY

P = guided.GuidedParams()
W = P.w_avoid


@pytest.mark.parametrize(
    "fl,fr,rl,rr,turn_sign,active,v,w",
    [
        (1, 1, 0, 0, 1.0, True, 0.0, W),  # both front: turn, direction from the draw
        (1, 1, 0, 0, -1.0, True, 0.0, -W),
        (1, 1, 1, 1, 1.0, True, 0.0, W),  # both front has priority over both rear
        (0, 0, 1, 1, 1.0, True, P.v_avoid, 0.0),  # both rear: forward
        (0, 1, 0, 0, 1.0, True, 0.0, W),  # right only: turn left (w > 0)
        (0, 1, 0, 1, -1.0, True, 0.0, W),
        (1, 0, 0, 0, 1.0, True, 0.0, -W),  # left only: turn right
        (0, 0, 1, 0, 1.0, True, 0.0, -W),
        (1, 0, 0, 1, 1.0, False, 0.0, 0.0),  # diagonal: no rule, force field
        (0, 0, 0, 0, 1.0, False, 0.0, 0.0),
    ],
)
def test_avoidance_rules(fl, fr, rl, rr, turn_sign, active, v, w):
    detected = jnp.array([fl, fr, rl, rr], bool)
    got_active, cmd = guided.avoidance(detected, jnp.float32(turn_sign), P)
    assert bool(got_active) == active
    if active:
        np.testing.assert_allclose(np.asarray(cmd), [v, w], atol=1e-6)


@jax.jit
def _guided_command(p: sensing.Poses, turn_sign):
    ir = sensing.ir_sensors(p, GEOMETRY, P.ir_range)
    return guided.guided_command(
        ir, p.other_xy, p.other_yaw, p.guide_xy, p.guide_yaw, turn_sign, P,
        GEOMETRY.hull_half_segment, GEOMETRY.hull_radius,
    )  # fmt: skip


def _command(other_xy, other_yaw, guide_xy, guide_yaw, turn_sign=1.0):
    """The guided robot's (v, w) from its IR sensors' rays in these poses (one compiled call)."""
    p = sensing.Poses(
        guide_xy=jnp.array(guide_xy, jnp.float32),
        guide_yaw=jnp.float32(guide_yaw),
        neck=jnp.float32(0.0),
        other_xy=jnp.array(other_xy, jnp.float32),
        other_yaw=jnp.float32(other_yaw),
    )
    return np.asarray(_guided_command(p, jnp.float32(turn_sign)))


def test_ir_rules_fire_from_real_rays():
    # Guiding robot across the guided robot's path ahead -> both front -> turn in place.
    np.testing.assert_allclose(_command((0, 0), 0.0, (0.25, 0), math.pi / 2, -1.0), [0, -W])
    # Guiding robot right behind -> both rear -> forward.
    np.testing.assert_allclose(_command((0, 0), 0.0, (-0.25, 0), math.pi / 2), [P.v_avoid, 0])
    # Field walls: the command is the rule's exactly (v == 0; the field alone would drive on).
    # Wall on the right only (south wall, heading east) -> turn left.
    np.testing.assert_array_equal(_command((0, -0.73), 0.0, (0, 0.5), 0.0), [0, W])
    # Wall on the left only (north wall, heading east) -> turn right.
    np.testing.assert_array_equal(_command((-0.5, 0.73), 0.0, (0, -0.5), 0.0), [0, -W])
    # Wall on the left only (south wall, heading west) -> turn right.
    np.testing.assert_array_equal(_command((0.3, -0.73), math.pi, (0, 0.5), 0.0), [0, -W])
    # Nothing near: the field's command (toward the centre) with v > 0.
    v, w = _command((0.3, 0.0), math.pi, (-0.5, -0.5), 0.0)
    assert v == pytest.approx(P.v_home) and w == pytest.approx(0.0, abs=1e-5)


def _field(other_xy, guide_xy, near):
    return np.asarray(
        guided.force_field(jnp.array(other_xy), jnp.array(guide_xy), jnp.bool_(near), P)
    )


@pytest.mark.parametrize("x,y", [(0.5, 0.3), (-0.6, -0.2), (0.1, -0.6), (-0.3, 0.5)])
def test_far_field_points_to_the_centre(x, y):
    f = _field((x, y), (-x, -y), near=False)
    to_centre = -np.array([x, y]) / math.hypot(x, y)
    assert np.dot(f, to_centre) / np.linalg.norm(f) == pytest.approx(1.0, abs=1e-6)
    assert np.linalg.norm(f) == pytest.approx(P.v_home, rel=1e-5)
    # Slows down inside home_slow_radius of the centre.
    assert np.linalg.norm(_field((0.05, 0.0), (0.5, 0.5), near=False)) == pytest.approx(0.025)


@pytest.mark.parametrize("x,y", [(0.3, 0.0), (-0.3, -0.4), (0.0, 0.2), (0.5, -0.5)])
def test_near_field_points_away_from_the_guide(x, y):
    other = np.array([x, y])
    guide = other + np.array([0.0, -0.25])  # approaching from below, as in Fig. 7 (right)
    f = _field(other, guide, near=True)
    away = (other - guide) / np.linalg.norm(other - guide)
    cos = np.dot(f, away) / np.linalg.norm(f)
    assert cos >= math.cos(P.flee_max_angle) - 1e-6
    assert np.linalg.norm(f) == pytest.approx(P.v_flee, rel=1e-5)
    phi = P.flee_max_angle * np.clip(x / P.flee_angle_scale, -1, 1)
    assert cos == pytest.approx(math.cos(phi), abs=1e-5)


def test_same_relative_position_moves_differently_in_two_places():
    offset = np.array([0.0, -0.25])  # guiding robot below the guided robot in both places
    left = _field((-0.4, 0.0), np.array([-0.4, 0.0]) + offset, near=True)
    right = _field((0.4, 0.0), np.array([0.4, 0.0]) + offset, near=True)
    angle = math.atan2(left[1], left[0]) - math.atan2(right[1], right[0])
    assert abs(angle) == pytest.approx(2 * P.flee_max_angle, abs=1e-5)  # 90 deg apart
    # Pushed up, both veer toward the centre line x = 0 (toward the cage's opening).
    assert left[0] > 0 and right[0] < 0 and left[1] > 0 and right[1] > 0


def test_near_switches_at_the_stated_radius():
    # Guiding robot's hull (lying along x) at 0.14 m vs 0.16 m from the guided robot's centre.
    other = jnp.array([0.0, 0.0])
    for gap, near in ((0.14, True), (0.16, False)):
        guide = jnp.array([0.0, -(gap + GEOMETRY.hull_radius)])
        d = guided.guide_hull_distance(
            other, guide, jnp.float32(0.0), GEOMETRY.hull_half_segment, GEOMETRY.hull_radius
        )
        assert float(d) == pytest.approx(gap, abs=1e-6)
        assert bool(d < P.near_radius) == near


def test_field_command_steers_along_the_field():
    cmd = jax.jit(guided.field_command)
    v, w = np.asarray(cmd(jnp.array([0.1, 0.0]), jnp.float32(0.0), P))
    assert v == pytest.approx(0.1) and w == pytest.approx(0.0)
    v, w = np.asarray(cmd(jnp.array([0.0, 0.1]), jnp.float32(0.0), P))  # 90 deg to the left
    assert v == pytest.approx(0.0, abs=1e-7) and w == pytest.approx(P.w_max)
    v, w = np.asarray(cmd(jnp.array([0.1, 0.1]), jnp.float32(0.0), P))
    assert v == pytest.approx(0.1 * math.sqrt(2) * math.cos(math.pi / 4))
    assert w == pytest.approx(min(P.k_turn * math.pi / 4, P.w_max))
