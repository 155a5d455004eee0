"""The arena's physics: MJX against C MuJoCo under the same controls, and drive tracking."""

import math

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from jaxattn.tasks.guiding.model import GEOMETRY, QPOS, mj_model, mjx_model

# Stated tolerance of MJX (float32) against C MuJoCo (float64) over 3 s of motion with wall and
# robot-robot contacts: 1 mm in position, 1 mrad in angle (measured: a few micrometres).
POS_TOL, ANGLE_TOL = 1e-3, 1e-3
DT = mj_model().opt.timestep
STEPS = round(3.0 / DT)  # every rollout's length: one compiled MJX rollout for the module


def _mjx_body(d, u):
    d = mjx.step(mjx_model(), d.replace(ctrl=u))
    return d, (d.qpos, (d._impl.contact.dist < 0).sum())


_mjx_rollout = jax.jit(lambda d, u: jax.lax.scan(_mjx_body, d, u))


def _rollouts(q0, controls):
    model, data = mj_model(), mujoco.MjData(mj_model())
    data.qpos[:] = q0
    c_traj, ncon = [], []
    for u in controls:
        data.ctrl[:] = u
        mujoco.mj_step(model, data)
        c_traj.append(data.qpos.copy())
        ncon.append(data.ncon)
    d0 = mjx.make_data(mjx_model()).replace(qpos=jnp.asarray(q0, jnp.float32))
    _, (j_traj, j_ncon) = _mjx_rollout(d0, jnp.asarray(controls, jnp.float32))
    return np.array(c_traj), np.asarray(j_traj), np.array(ncon), np.asarray(j_ncon)


def _check(c_traj, j_traj):
    err = np.abs(j_traj - c_traj)
    assert err[:, [0, 1, 4, 5]].max() < POS_TOL
    assert err[:, [2, 3, 6]].max() < ANGLE_TOL


@pytest.mark.timeout(120)
def test_mjx_matches_cpu_mujoco_with_wall_contacts():
    t = np.arange(STEPS) * DT
    controls = np.stack(
        [np.full_like(t, 0.18), np.full_like(t, 0.06), 0.4 * np.sin(t), 0.6 * np.sin(2 * t),
         np.full_like(t, -0.05), np.full_like(t, -0.2), np.full_like(t, -0.5)], axis=1,
    )  # fmt: skip
    q0 = np.array([0.45, 0.0, 0.3, 0.0, -0.3, -0.45, -1.2])
    c_traj, j_traj, ncon, j_ncon = _rollouts(q0, controls)
    assert ncon[-20:].min() >= 2 and j_ncon[-20:].min() >= 2  # both robots against walls
    _check(c_traj, j_traj)
    assert _mjx_rollout._cache_size() == 1  # one program for every rollout of the module
    # The walls hold: a hull pressed into a wall with its full traction sinks in by < 3 cm.
    limit = GEOMETRY.field_half - GEOMETRY.hull_radius + 0.03
    assert np.abs(j_traj[:, [0, 1, 4, 5]]).max() < limit


@pytest.mark.timeout(120)
def test_mjx_matches_cpu_mujoco_when_one_robot_pushes_the_other():
    controls = np.tile(np.array([0.0, 0.15, 0.0, 0.0, 0.0, 0.0, 0.0]), (STEPS, 1))
    # Guide below the other robot, both along y, 0.3 m apart: the guide drives up into it.
    q0 = np.array([0.0, -0.4, math.pi / 2, 0.0, 0.0, -0.1, math.pi / 2])
    c_traj, j_traj, ncon, _ = _rollouts(q0, controls)
    assert ncon.max() >= 1
    assert c_traj[-1, QPOS["other_y"]] > 0.05  # the other robot was pushed ahead
    _check(c_traj, j_traj)
    assert _mjx_rollout._cache_size() == 1


@pytest.mark.timeout(60)
def test_differential_drive_tracks_commands():
    # World-frame servo targets (v cos yaw, v sin yaw, w) from v = 0.2 m/s, w = 1 rad/s.
    model, data = mj_model(), mujoco.MjData(mj_model())
    data.qpos[:] = [-0.2, -0.4, 0.0, 0.0, 0.5, -0.5, 0.0]  # a 0.2 m circle touching nothing
    for _ in range(round(2.0 / DT)):
        yaw = data.qpos[QPOS["guide_yaw"]]
        data.ctrl[:] = [0.2 * math.cos(yaw), 0.2 * math.sin(yaw), 1.0, 0.0, 0.0, 0.0, 0.0]
        mujoco.mj_step(model, data)
    v = data.qvel[:2]
    yaw = data.qpos[QPOS["guide_yaw"]]
    forward = v[0] * math.cos(yaw) + v[1] * math.sin(yaw)
    lateral = -v[0] * math.sin(yaw) + v[1] * math.cos(yaw)
    assert forward == pytest.approx(0.2, rel=0.05)
    assert abs(lateral) < 0.03  # the tracks hardly slip sideways
    assert data.qvel[QPOS["guide_yaw"]] == pytest.approx(1.0, rel=0.05)
    assert data.qpos[QPOS["guide_yaw"]] == pytest.approx(2.0, abs=0.15)
