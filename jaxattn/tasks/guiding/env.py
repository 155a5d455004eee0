"""The guiding task (docs/spec.md §3) as pure, jittable, vmappable functions at primitive level.

``reset(key, params) -> state`` and ``step(key, state, action, params) ->
(state, obs, reward, done, info)``; one call of ``step`` runs one primitive of Table III to its
end. Inside, a ``lax.while_loop`` over control ticks (``control_substeps`` physics steps each,
a ``lax.scan`` of ``mjx.step``) runs exactly the primitive's duration: a 1 s primitive costs 1 s
of physics, not the 5 s of the longest one. Under ``vmap`` the loop runs until the longest
primitive of the batch is over while the worlds that are done keep their state (the batched
while loop selects), so every world still simulates exactly its own primitive's duration.

For many worlds, the asynchronous API at the end of this module (``async_reset``,
``async_step``, ``decides``) advances every world by one 1 s segment at a time instead, each
world running its own primitive and starting the next one when it ends, so that no world waits
for another's longer primitive; it is what the trainer and the estimator fill use.

Randomness. ``step`` uses its key for one draw only: the sign of the guided robot's random turn
when both front IR sensors fire (Table IV), one sign per primitive. ``draw_noise(key)`` makes
that draw and ``step_with_noise(noise, state, action, params)`` is ``step`` with the draw given,
so a trainer can pre-draw randomness in bulk. ``reset`` draws the two robots' starting poses.

Rewards (docs/spec.md §3, paper values), one per primitive, the largest that applies:
- 10 when, after the primitive, the guided robot is inside the cage and the guiding robot sees
  it (success; the episode ends);
- 1 when the guided robot and the cage overlapped in the image before the primitive and the
  guiding robot moved toward the guided robot during it (its displacement along the line to the
  guided robot at the start exceeds ``toward_threshold``, 0.05 m, chosen);
- 0.1 when the guided robot and the cage overlap in the image after the primitive;
- 0 otherwise.
The episode also ends once its simulated time reaches ``time_limit`` (30 s, chosen:
docs/spec.md §3); ``info["truncated"]`` marks that case.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from flax import struct

from jaxattn.core import defaults as D
from jaxattn.tasks.guiding import guided as guided_lib
from jaxattn.tasks.guiding import primitives as prim
from jaxattn.tasks.guiding import sensing
from jaxattn.tasks.guiding.model import (
    GEOMETRY,
    QPOS,
    ArenaGeometry,
    PhysicsConfig,
    mjx,  # imported there without its Warp notice
    mjx_model,
)

__all__ = [
    "GuidingParams",
    "GuidingState",
    "GuidingNoise",
    "reset",
    "step",
    "step_with_noise",
    "step_with_trace",
    "draw_noise",
    "observe",
    "camera",
    "ticks_per_primitive",
    "state_from_poses",
    "AsyncState",
    "Running",
    "as_async",
    "async_reset",
    "async_step",
    "async_step_with_noise",
    "decides",
    "segment_ticks",
    "segment_seconds",
    "max_segments",
]


@struct.dataclass
class GuidingParams:
    """Everything the task needs. Fields marked static shape the compiled program."""

    guided: guided_lib.GuidedParams = dataclasses.field(default_factory=guided_lib.GuidedParams)
    guide: prim.GuideParams = dataclasses.field(default_factory=prim.GuideParams)
    fov_half: float = 1.0  # rad: 2 rad field of view (paper)
    time_limit: float = D.GUIDING_TIME_LIMIT  # s of simulated time per episode (chosen)
    toward_threshold: float = 0.05  # m (chosen)
    reward_overlap: float = D.GUIDING_REWARDS["reward_overlap"]  # paper
    reward_toward: float = D.GUIDING_REWARDS["reward_toward"]  # paper
    reward_success: float = D.GUIDING_REWARDS["reward_success"]  # paper
    geometry: ArenaGeometry = struct.field(pytree_node=False, default=GEOMETRY)
    physics: PhysicsConfig = struct.field(pytree_node=False, default_factory=PhysicsConfig)
    control_substeps: int = struct.field(pytree_node=False, default=2)  # 0.1 s control period
    pixels: int = struct.field(pytree_node=False, default=64)  # paper
    durations: tuple[float, ...] = struct.field(pytree_node=False, default=prim.DURATIONS)

    @property
    def control_dt(self) -> float:
        return self.physics.timestep * self.control_substeps


@struct.dataclass
class GuidingState:
    """One world. Shapes without a batch axis."""

    data: mjx.Data  # the MJX physics state
    target_est: jax.Array  # (2,) float32, where the guiding robot last saw the guided robot
    neck_cmd: jax.Array  # () float32, the neck servo's current target (rad)
    time: jax.Array  # () float32, simulated seconds since reset
    steps: jax.Array  # () int32, primitives since reset


class GuidingNoise(NamedTuple):
    """The random draws of one ``step``."""

    turn_sign: jax.Array  # () float32, +-1: direction of the both-front avoidance turn


def ticks_per_primitive(params: GuidingParams) -> tuple[int, ...]:
    """Control ticks of each primitive; each duration must be a whole number of ticks."""
    ticks = []
    for d in params.durations:
        n = round(d / params.control_dt)
        if not math.isclose(n * params.control_dt, d, rel_tol=1e-6):
            raise ValueError(f"duration {d} s is not a multiple of {params.control_dt} s")
        ticks.append(n)
    return tuple(ticks)


@functools.lru_cache(maxsize=8)
def _template(geometry: ArenaGeometry, physics: PhysicsConfig) -> mjx.Data:
    with jax.ensure_compile_time_eval():
        return mjx.make_data(
            mjx_model(geometry, physics), impl="jax", device=jax.local_devices()[0]
        )


def make_template(params: GuidingParams) -> None:
    """Build (and cache) the arena's MJX data template now, on this process's first device
    and outside any trace (the trainer's ``shard_map`` over a multi-process mesh)."""
    _template(params.geometry, params.physics)


def _qpos(guide_xy, guide_yaw, neck, other_xy, other_yaw) -> jax.Array:
    q = jnp.zeros(7, jnp.float32)
    q = q.at[QPOS["guide_x"]].set(guide_xy[0]).at[QPOS["guide_y"]].set(guide_xy[1])
    q = q.at[QPOS["guide_yaw"]].set(guide_yaw).at[QPOS["neck"]].set(neck)
    q = q.at[QPOS["other_x"]].set(other_xy[0]).at[QPOS["other_y"]].set(other_xy[1])
    return q.at[QPOS["other_yaw"]].set(other_yaw)


def state_from_poses(
    guide_xy, guide_yaw, other_xy, other_yaw, params: GuidingParams, neck=0.0
) -> GuidingState:
    """A state at rest with the given poses (also used by tests and pictures)."""
    data = _template(params.geometry, params.physics)
    qpos = _qpos(
        jnp.asarray(guide_xy, jnp.float32),
        jnp.asarray(guide_yaw, jnp.float32),
        jnp.asarray(neck, jnp.float32),
        jnp.asarray(other_xy, jnp.float32),
        jnp.asarray(other_yaw, jnp.float32),
    )
    return GuidingState(
        data=data.replace(qpos=qpos, ctrl=jnp.zeros_like(data.ctrl).at[3].set(neck)),
        target_est=jnp.asarray(other_xy, jnp.float32),
        neck_cmd=jnp.asarray(neck, jnp.float32),
        time=jnp.zeros((), jnp.float32),
        steps=jnp.zeros((), jnp.int32),
    )


def reset(key: jax.Array, params: GuidingParams) -> GuidingState:
    """A new episode: the guided robot anywhere in the lower part of the field (outside the
    cage), the guiding robot at least 0.4 m from it, both headings uniform, neck straight. The
    guiding robot starts knowing where the guided robot is (its estimate is the true position).
    """
    k_other, k_guide, k_yaw = jax.random.split(key, 3)
    other_xy = jax.random.uniform(k_other, (2,), minval=jnp.array([-0.5, -0.55]),
                                  maxval=jnp.array([0.5, 0.15]))  # fmt: skip
    candidates = jax.random.uniform(k_guide, (16, 2), minval=-0.6, maxval=jnp.array([0.6, 0.2]))
    ok = jnp.linalg.norm(candidates - other_xy, axis=1) >= 0.4
    # At least one of 16 candidates is valid with probability > 1 - 1e-6; else mirror through 0.
    guide_xy = jnp.where(ok.any(), candidates[jnp.argmax(ok)], -other_xy * 0.4 / jnp.maximum(
        jnp.linalg.norm(other_xy), 1e-3) + other_xy)  # fmt: skip
    yaws = jax.random.uniform(k_yaw, (2,), minval=-jnp.pi, maxval=jnp.pi)
    return state_from_poses(guide_xy, yaws[0], other_xy, yaws[1], params)


def camera(state: GuidingState, params: GuidingParams) -> sensing.CameraView:
    p = sensing.poses_from_qpos(state.data.qpos)
    return sensing.camera_view(p, params.geometry, params.fov_half, params.pixels)


def observe(state: GuidingState, params: GuidingParams) -> jax.Array:
    """The 7 Table II features (float32 (7,)), see ``sensing.observation_vector``."""
    p = sensing.poses_from_qpos(state.data.qpos)
    view = sensing.camera_view(p, params.geometry, params.fov_half, params.pixels)
    return sensing.observation_vector(p, view, params.geometry)


def draw_noise(key: jax.Array) -> GuidingNoise:
    sign = jnp.where(jax.random.bernoulli(key), 1.0, -1.0).astype(jnp.float32)
    return GuidingNoise(turn_sign=sign)


def _drive_ctrl(qpos: jax.Array, guide_cmd: jax.Array, other_cmd: jax.Array) -> jax.Array:
    """World-frame servo targets of differential drive: (v cos yaw, v sin yaw, w) per robot."""
    yg, yo = qpos[QPOS["guide_yaw"]], qpos[QPOS["other_yaw"]]
    return jnp.stack([
        guide_cmd[0] * jnp.cos(yg), guide_cmd[0] * jnp.sin(yg), guide_cmd[1], guide_cmd[2],
        other_cmd[0] * jnp.cos(yo), other_cmd[0] * jnp.sin(yo), other_cmd[1],
    ])  # fmt: skip


def _commands(state: GuidingState, action, start, noise: GuidingNoise, params: GuidingParams):
    """One control tick: sense, update the target estimate, compute both robots' commands."""
    g = params.geometry
    p = sensing.poses_from_qpos(state.data.qpos)
    view = sensing.camera_view(p, g, params.fov_half, params.pixels)
    target_est = jnp.where(view.other_visible, p.other_xy, state.target_est)
    cage_xy = jnp.asarray(g.cage_centre, jnp.float32)
    guide_cmd = prim.guide_command(
        action, p, view, target_est, state.neck_cmd, start, cage_xy, params.guide, g
    )
    ir = sensing.ir_sensors(p, g, params.guided.ir_range)
    other_cmd = guided_lib.guided_command(
        ir, p.other_xy, p.other_yaw, p.guide_xy, p.guide_yaw, noise.turn_sign, params.guided,
        g.hull_half_segment, g.hull_radius,
    )  # fmt: skip
    return target_est, guide_cmd, other_cmd


def step_with_noise(
    noise: GuidingNoise, state: GuidingState, action: jax.Array, params: GuidingParams
) -> tuple[GuidingState, jax.Array, jax.Array, jax.Array, dict[str, Any]]:
    """``step`` with its random draw given (see the module docstring)."""
    return _primitive(noise, state, action, params, trace=False)[:5]


def step_with_trace(
    key: jax.Array, state: GuidingState, action: jax.Array, params: GuidingParams
) -> tuple[GuidingState, jax.Array, jax.Array, jax.Array, dict[str, Any], dict[str, jax.Array]]:
    """``step`` plus the state at every control tick, for pictures and debugging.

    The trace has one row per tick of the longest primitive (``max(ticks_per_primitive)``):
    ``qpos`` (ticks, 7), ``obs`` (ticks, 7) and ``valid`` (ticks,) marking the ticks that this
    primitive ran. It runs a ``lax.scan`` over all those ticks, so it is slower than ``step``;
    the resulting state is the same.
    """
    return _primitive(draw_noise(key), state, action, params, trace=True)


class Running(NamedTuple):
    """The primitive a world is running: what it fixed when it started. Shapes: ()."""

    action: jax.Array  # int32
    ticks_left: jax.Array  # int32 control ticks still to run; 0: idle, a new action is due
    start: prim.PrimitiveStart
    turn_sign: jax.Array  # float32, the primitive's draw (GuidingNoise.turn_sign)
    time0: jax.Array  # float32, simulated time when it started
    guide_xy0: jax.Array  # (2,) where both robots were when it started (for the reward)
    other_xy0: jax.Array
    overlap0: jax.Array  # bool, guided robot and cage overlapped in the image at the start


def _begin(noise: GuidingNoise, state: GuidingState, action, params: GuidingParams) -> Running:
    g = params.geometry
    action = jnp.asarray(action, jnp.int32)
    p0 = sensing.poses_from_qpos(state.data.qpos)
    view0 = sensing.camera_view(p0, g, params.fov_half, params.pixels)
    est0 = jnp.where(view0.other_visible, p0.other_xy, state.target_est)
    cage_xy = jnp.asarray(g.cage_centre, jnp.float32)
    return Running(
        action=action,
        ticks_left=jnp.asarray(ticks_per_primitive(params), jnp.int32)[action],
        start=prim.primitive_start(p0, est0, cage_xy, params.guide),
        turn_sign=jnp.asarray(noise.turn_sign, jnp.float32),
        time0=state.time,
        guide_xy0=p0.guide_xy,
        other_xy0=p0.other_xy,
        overlap0=view0.overlap,
    )


def _tick(s: GuidingState, run: Running, params: GuidingParams) -> GuidingState:
    """One control tick of the running primitive: sense, command, ``control_substeps`` physics
    steps with the command held (the world-frame servo targets follow the yaw)."""
    model = mjx_model(params.geometry, params.physics)
    noise = GuidingNoise(turn_sign=run.turn_sign)
    target_est, guide_cmd, other_cmd = _commands(s, run.action, run.start, noise, params)

    def physics(data, _):
        ctrl = _drive_ctrl(data.qpos, guide_cmd, other_cmd)
        return mjx.step(model, data.replace(ctrl=ctrl)), None

    data, _ = jax.lax.scan(physics, s.data, None, length=params.control_substeps)
    return s.replace(data=data, target_est=target_est, neck_cmd=guide_cmd[2])


def _finish(run: Running, new: GuidingState, params: GuidingParams):
    """The primitive is over: its observation, reward, end of episode and info."""
    g = params.geometry
    durations = jnp.asarray(params.durations, jnp.float32)
    p1 = sensing.poses_from_qpos(new.data.qpos)
    view1 = sensing.camera_view(p1, g, params.fov_half, params.pixels)
    obs = sensing.observation_vector(p1, view1, g)
    new = new.replace(
        target_est=jnp.where(view1.other_visible, p1.other_xy, new.target_est),
        time=run.time0 + durations[run.action],
        steps=new.steps + 1,
    )

    line = run.other_xy0 - run.guide_xy0
    line = line / jnp.maximum(jnp.linalg.norm(line), 1e-6)
    moved_toward = jnp.dot(p1.guide_xy - run.guide_xy0, line) > params.toward_threshold
    success = view1.success_seen
    reward = jnp.where(
        success,
        params.reward_success,
        jnp.where(
            run.overlap0 & moved_toward,
            params.reward_toward,
            jnp.where(view1.overlap, params.reward_overlap, 0.0),
        ),
    ).astype(jnp.float32)
    timeout = new.time >= params.time_limit - 1e-4
    done = success | timeout
    info = {
        "target_image_x": obs[1],  # the guided robot's image centre after the primitive
        "success": success,
        "truncated": timeout & ~success,
        "overlap": view1.overlap,
        "moved_toward": moved_toward,
        "duration": durations[run.action],
        "time": new.time,
    }
    return new, obs, reward, done, info


def _primitive(noise, state, action, params: GuidingParams, trace: bool):
    g = params.geometry
    run = _begin(noise, state, action, params)

    def tick(carry):
        i, s = carry
        return i + 1, _tick(s, run, params)

    start_carry = (jnp.zeros((), jnp.int32), state)
    if trace:

        def traced(carry, _):
            i, s = carry
            active = i < run.ticks_left
            _, s_next = tick(carry)
            s_next = jax.tree.map(lambda a, b: jnp.where(active, a, b), s_next, s)
            p = sensing.poses_from_qpos(s_next.data.qpos)
            o = sensing.observation_vector(
                p, sensing.camera_view(p, g, params.fov_half, params.pixels), g
            )
            return (i + 1, s_next), {"qpos": s_next.data.qpos, "obs": o, "valid": active}

        max_ticks = max(ticks_per_primitive(params))
        (_, new), ticks = jax.lax.scan(traced, start_carry, None, length=max_ticks)
    else:
        _, new = jax.lax.while_loop(lambda c: c[0] < run.ticks_left, tick, start_carry)
        ticks = None
    return (*_finish(run, new, params), ticks)


def step(
    key: jax.Array, state: GuidingState, action: jax.Array, params: GuidingParams
) -> tuple[GuidingState, jax.Array, jax.Array, jax.Array, dict[str, Any]]:
    """Run primitive ``action`` (int in [0, 8)) to its end; see the module docstring."""
    return step_with_noise(draw_noise(key), state, action, params)


# -- asynchronous stepping: every world runs its own primitive ----------------------------------
#
# Under ``vmap``, ``step`` runs until the longest primitive of the batch is over (A6 lasts 5 s,
# a uniformly random primitive 1.75 s on average), so most worlds wait most of the time. The
# asynchronous API steps every world by one *segment* instead: the greatest common divisor of
# the primitives' durations (1 s with the paper's durations and the 0.1 s control period).
# Every primitive lasts a whole number of segments, so no world ever waits. A world whose
# primitive is over takes a new action at the start of the next segment; the others ignore the
# action they are given and go on. A primitive run segment by segment is the same computation,
# tick for tick, as ``step`` (tested), with the same reward, end of episode and time limit.


class AsyncState(NamedTuple):
    """One world of the asynchronous API: its arena state and the primitive it is running."""

    env: GuidingState
    run: Running


def segment_ticks(params: GuidingParams) -> int:
    """Control ticks of one segment of the asynchronous API: the GCD of the primitives' ticks."""
    return math.gcd(*ticks_per_primitive(params))


def segment_seconds(params: GuidingParams) -> float:
    return segment_ticks(params) * params.control_dt


def max_segments(params: GuidingParams) -> int:
    """The most segments an episode can last: the last primitive starts before the time limit
    and may be the longest."""
    seg = segment_ticks(params)
    starts = math.ceil(params.time_limit / (seg * params.control_dt) - 1e-6)
    return starts - 1 + max(ticks_per_primitive(params)) // seg


def as_async(state: GuidingState, params: GuidingParams) -> AsyncState:
    """``state`` with no primitive running: the next segment takes an action."""
    run = _begin(GuidingNoise(turn_sign=jnp.float32(1.0)), state, 0, params)
    return AsyncState(env=state, run=run._replace(ticks_left=jnp.int32(0)))


def async_reset(key: jax.Array, params: GuidingParams) -> AsyncState:
    """``reset``, with no primitive running (the first segment takes an action)."""
    return as_async(reset(key, params), params)


def decides(state: AsyncState) -> jax.Array:
    """Whether the world's primitive is over, so that the action given to the next
    ``async_step_with_noise`` starts a new one (bool ())."""
    return state.run.ticks_left == 0


def async_step_with_noise(
    noise: GuidingNoise, state: AsyncState, action: jax.Array, params: GuidingParams
) -> tuple[AsyncState, jax.Array, jax.Array, jax.Array, dict[str, Any]]:
    """Advance one world by one segment (see above).

    If the world ``decides``, primitive ``action`` starts with ``noise``'s draw; otherwise both
    are ignored and the running primitive goes on. Returns ``(state, obs, reward, done, info)``:
    ``reward`` and ``done`` are the primitive's (as ``step`` gives them) in the segment where it
    ends and 0 / False before; ``info["ended"]`` marks that segment, ``info["decided"]`` the
    segment where a primitive started; the other entries are ``step``'s, valid where ended.
    """
    seg = segment_ticks(params)
    new_primitive = decides(state)
    fresh = _begin(noise, state.env, action, params)
    run = jax.tree.map(lambda a, b: jnp.where(new_primitive, a, b), fresh, state.run)
    s, _ = jax.lax.scan(lambda s, _: (_tick(s, run, params), None), state.env, None, length=seg)
    ticks_left = run.ticks_left - seg
    ended = ticks_left <= 0
    total = jnp.asarray(ticks_per_primitive(params), jnp.int32)[run.action]
    s = s.replace(time=run.time0 + (total - ticks_left).astype(jnp.float32) * params.control_dt)
    finished, obs, reward, done, info = _finish(run, s, params)
    env = jax.tree.map(lambda a, b: jnp.where(ended, a, b), finished, s)
    info = dict(info, ended=ended, decided=new_primitive)
    new = AsyncState(env=env, run=run._replace(ticks_left=jnp.maximum(ticks_left, 0)))
    return new, obs, jnp.where(ended, reward, 0.0), ended & done, info


def async_step(
    key: jax.Array, state: AsyncState, action: jax.Array, params: GuidingParams
) -> tuple[AsyncState, jax.Array, jax.Array, jax.Array, dict[str, Any]]:
    """``async_step_with_noise`` with the draw made from ``key`` (used only if it decides)."""
    return async_step_with_noise(draw_noise(key), state, action, params)
