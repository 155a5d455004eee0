"""Camera features and IR rays of the guiding arena in crafted poses (numbers asserted)."""

import math

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from jaxattn.tasks import guiding
from jaxattn.tasks.guiding import sensing
from jaxattn.tasks.guiding.model import GEOMETRY, mj_model

PARAMS = guiding.GuidingParams()
PIXEL = 1.0 / 64


@jax.jit
def _features(qpos):
    p = sensing.poses_from_qpos(qpos)
    view = sensing.camera_view(p, GEOMETRY, PARAMS.fov_half, PARAMS.pixels)
    obs = sensing.observation_vector(p, view, GEOMETRY)
    return obs, view, sensing.ir_sensors(p, GEOMETRY, 10.0)


def qpos(guide_xy, guide_yaw, other_xy, other_yaw, neck=0.0):
    return jnp.array([*guide_xy, guide_yaw, neck, *other_xy, other_yaw], jnp.float32)


def at_bearing(b, dist=0.5, guide_xy=(0.0, -0.4), yaw=math.pi / 2):
    """Guided-robot position at bearing ``b`` (left > 0) and ``dist`` from the camera."""
    eye = np.array(guide_xy) + GEOMETRY.head_forward * np.array([math.cos(yaw), math.sin(yaw)])
    return tuple(eye + dist * np.array([math.cos(yaw + b), math.sin(yaw + b)]))


def test_dead_ahead_is_image_centre_and_overlaps_the_cage():
    obs, view, _ = _features(qpos((0.0, -0.4), math.pi / 2, (0.0, 0.0), math.pi / 2))
    obs = np.asarray(obs)
    assert obs.dtype == np.float32 and obs.shape == (7,)
    assert abs(obs[1] - 0.5) <= PIXEL  # guided robot dead ahead
    assert abs(obs[4] - 0.5) <= PIXEL  # cage dead ahead too
    # Left cage edge (-0.22, 0.35) from the camera at (0, -0.32): bearing atan(0.22 / 0.67).
    u_left = 0.5 - 0.5 * math.tan(math.atan2(0.22, 0.67)) / math.tan(1.0)
    assert abs(obs[5] - u_left) <= PIXEL and abs(obs[6] - (1 - u_left)) <= PIXEL
    assert obs[5] < obs[4] < obs[6]
    assert bool(view.overlap)
    assert obs[0] == pytest.approx(0.5)  # neck straight


@pytest.mark.parametrize("b,expected", [(0.99, 0.0), (-0.99, 1.0), (0.5, None), (-0.5, None)])
def test_image_position_across_the_view(b, expected):
    obs, view, _ = _features(qpos((0.0, -0.4), math.pi / 2, at_bearing(b), 0.0))
    x = float(obs[1])
    if expected is None:
        assert abs(x - (0.5 - 0.5 * math.tan(b) / math.tan(1.0))) <= PIXEL
    else:
        assert abs(x - expected) <= PIXEL  # the edge pixel
    assert float(view.other_bearing) == pytest.approx(b, abs=1e-4)


@pytest.mark.parametrize("b", [1.02, -1.02, math.pi / 2, math.pi])
def test_outside_the_view_is_not_seen(b):
    obs, view, _ = _features(qpos((0.0, -0.4), math.pi / 2, at_bearing(b), 0.0))
    assert not bool(view.other_visible)
    np.testing.assert_array_equal(np.asarray(obs[1:4]), [-1.0, -1.0, -1.0])


def test_neck_turns_the_view():
    # Target 0.8 rad to the left: in view straight, centred with the neck at 0.8 rad.
    target = at_bearing(0.8)
    straight, _, _ = _features(qpos((0.0, -0.4), math.pi / 2, target, 0.0))
    turned, _, _ = _features(qpos((0.0, -0.4), math.pi / 2, target, 0.0, neck=0.8))
    assert abs(float(straight[1]) - (0.5 - 0.5 * math.tan(0.8) / math.tan(1.0))) <= PIXEL
    assert abs(float(turned[1]) - 0.5) <= PIXEL
    assert float(turned[0]) == pytest.approx((0.8 + math.pi / 2) / math.pi, abs=1e-6)


def test_cage_wall_hides_the_guided_robot():
    # Guided robot inside the cage, guiding robot east of the cage looking west at it.
    inside = (0.0, 0.5)
    obs, view, _ = _features(qpos((0.6, 0.5), math.pi, inside, 0.0))
    assert abs(float(view.other_bearing)) < 0.05  # in the field of view ...
    assert not bool(view.other_visible)  # ... but behind the cage's right wall
    assert float(obs[1]) == -1.0 and not bool(view.success_seen)
    assert float(obs[4]) > 0  # the cage itself is seen
    # From the opening it is seen, and that is a success.
    obs, view, _ = _features(qpos((0.0, -0.2), math.pi / 2, inside, 0.0))
    assert bool(view.other_visible) and bool(view.success_seen)
    assert abs(float(obs[1]) - 0.5) <= PIXEL


def test_cage_edge_hidden_by_the_far_wall():
    # From the east, looking west across the cage: the left (west) edge lies behind the right
    # wall, the right (east) edge is the end of that wall itself and is seen.
    obs, _, _ = _features(qpos((0.6, 0.6), math.pi, (0.5, -0.5), 0.0))
    assert float(obs[4]) > 0
    assert float(obs[5]) == -1.0
    eye = np.array([0.6 - GEOMETRY.head_forward, 0.6])
    b = math.atan2(0.35 - eye[1], 0.22 - eye[0]) - math.pi  # bearing from the camera axis
    b = (b + math.pi) % (2 * math.pi) - math.pi
    assert abs(float(obs[6]) - (0.5 - 0.5 * math.tan(b) / math.tan(1.0))) <= PIXEL


@pytest.mark.parametrize(
    "other_yaw,cos_f,sin_f",
    [(math.pi / 2, 1.0, 0.5), (math.pi, 0.5, 1.0), (0.0, 0.5, 0.0), (-math.pi / 2, 0.0, 0.5),
     (math.pi / 2 + math.pi / 4, 0.5 * (1 + math.sqrt(0.5)), 0.5 * (1 + math.sqrt(0.5)))],
)  # fmt: skip
def test_heading_features(other_yaw, cos_f, sin_f):
    # Line of sight points along +y: heading theta = other_yaw - pi/2.
    obs, _, _ = _features(qpos((0.0, -0.4), math.pi / 2, (0.0, 0.0), other_yaw))
    assert float(obs[2]) == pytest.approx(cos_f, abs=1e-5)
    assert float(obs[3]) == pytest.approx(sin_f, abs=1e-5)


def _mj_ray_distances(q):
    """C MuJoCo's mj_ray from the four IR origins (hulls and walls only: geom group 0)."""
    model = mj_model()
    data = mujoco.MjData(model)
    data.qpos[:] = np.asarray(q, np.float64)
    mujoco.mj_forward(model, data)
    g = GEOMETRY
    x, y, yaw = float(q[4]), float(q[5]), float(q[6])
    other_body = model.body("other").id
    out = []
    for k, a in enumerate(sensing.IR_ANGLES):
        d = np.array([math.cos(yaw + a), math.sin(yaw + a), 0.0])
        end = (1 if k < 2 else -1) * g.hull_half_segment * np.array([math.cos(yaw), math.sin(yaw)])
        o = np.array([x, y]) + end + g.hull_radius * d[:2]
        geomid = np.zeros(1, np.int32)
        groups = np.array([1, 0, 0, 0, 0, 0], np.uint8)
        pnt = np.array([o[0], o[1], g.height])
        out.append(mujoco.mj_ray(model, data, pnt, d, groups, 1, other_body, geomid))
    return np.array(out)


def test_ir_rays_agree_with_mujoco_mj_ray():
    rng = np.random.default_rng(0)
    checked = 0
    for _ in range(60):
        other = rng.uniform(-0.6, 0.6, 2)
        guide = other + rng.uniform(-0.4, 0.4, 2)
        if np.linalg.norm(guide - other) < 0.3 or np.abs(guide).max() > 0.7:
            continue
        q = qpos(tuple(guide), rng.uniform(-3, 3), tuple(other), rng.uniform(-3, 3))
        _, _, ir = _features(q)
        if float(ir.min()) == 0.0:  # a sensor inside a wall (crafted overlap): mj_ray differs
            continue
        ref = _mj_ray_distances(np.asarray(q))
        np.testing.assert_allclose(np.asarray(ir), ref, atol=2e-4)
        checked += 1
    assert checked >= 15


def test_ir_detects_guide_in_front_and_behind():
    # Guide lying across the guided robot's path 0.25 m ahead: both front rays within 0.1 m.
    _, _, ir = _features(qpos((0.25, 0.0), math.pi / 2, (0.0, 0.0), 0.0))
    ir = np.asarray(ir)
    assert ir[0] < 0.1 and ir[1] < 0.1 and ir[2] > 0.3 and ir[3] > 0.3
    _, _, ir = _features(qpos((-0.25, 0.0), math.pi / 2, (0.0, 0.0), 0.0))
    ir = np.asarray(ir)
    assert ir[2] < 0.1 and ir[3] < 0.1 and ir[0] > 0.3 and ir[1] > 0.3
    # Field wall to the right (south): only the right rays see it, at the expected distance.
    _, _, ir = _features(qpos((0.0, 0.5), 0.0, (0.0, -0.7), 0.0))
    ir = np.asarray(ir)
    g = GEOMETRY
    origin_y = -0.7 - g.hull_radius * math.sin(math.pi / 6)
    expected = (origin_y + g.field_half) / math.sin(math.pi / 6)
    assert ir[1] == pytest.approx(expected, abs=1e-4) and ir[3] == pytest.approx(expected, abs=1e-4)
    assert ir[0] > 0.5 and ir[2] > 0.5


def test_ray_stadium_hand_computed():
    o, d = jnp.array([0.0, 0.0]), jnp.array([1.0, 0.0])
    a, b = jnp.array([1.0, -1.0]), jnp.array([1.0, 1.0])
    assert float(sensing.ray_stadium(o, d, a, b, 0.1)) == pytest.approx(0.9, abs=1e-6)
    # Along the segment's axis: the end cap.
    a, b = jnp.array([2.0, 0.0]), jnp.array([3.0, 0.0])
    assert float(sensing.ray_stadium(o, d, a, b, 0.1)) == pytest.approx(1.9, abs=1e-6)
    assert math.isinf(float(sensing.ray_stadium(o, -d, a, b, 0.1)))
    assert float(sensing.ray_stadium(jnp.array([2.5, 0.05]), d, a, b, 0.1)) == 0.0
