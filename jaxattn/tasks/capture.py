"""The capture task of the paper (§III, Fig. 2), as pure jittable functions.

A robot (a half circle of radius R) closes the vertical gap to an agent at speed ``v``, one
decision every ``dt``; it moves left / stays / moves right by ``delta``. The agent random-walks
horizontally, ``p += N(u, sigma2)`` (paper eq. 6), with the sign of ``u`` flipping every
``flip_every`` steps: the hidden rule a deep (velocity-aware) learner can exploit.

Order inside step k = 0..T-1 (SPEC §2): observe s_k, choose a_k, move the robot, move the agent,
flip u when due, shrink the gap. After step T-1 the gap is 0 and the trial ends with reward
+1 if ``|p - x_r| <= R`` (capture) else -1; every other step gives 0.

Observation: ``(dx, dy, ydot)`` = (p - x_r, remaining gap, the agent's last displacement / dt).

Two interfaces:
  * gymnax style, ``reset(key, params)`` / ``step(key, state, action, params)``;
  * bulk randomness for the trainer: :meth:`CaptureTask.draw_trial` draws a whole trial's noise
    in one call, and ``reset_from_noise`` / ``step_from_noise`` consume it. Both styles run the
    same dynamics code.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import jax
import jax.numpy as jnp
from flax import struct

from jaxattn.mesh import Mesh

LEFT, STAY, RIGHT = 0, 1, 2
N_ACTIONS = 3


@struct.dataclass
class CaptureParams:
    """Traced task parameters (vmappable; sweeps batch over them). Defaults: SPEC §2 (paper)."""

    robot_radius: jnp.ndarray = 0.1  # R [m]
    move: jnp.ndarray = 0.2  # Delta [m], the robot's horizontal move per action
    u0: jnp.ndarray = 0.2  # |u| [m], mean of the agent's move
    sigma2: jnp.ndarray = 0.15  # sigma^2 [m^2], variance of the agent's move
    flip_every: jnp.ndarray = 1  # n: the sign of u flips every n steps
    random_start_sign: jnp.ndarray = True  # (chosen) sign of u at a trial's start is +-1 at random

    def as_arrays(self) -> CaptureParams:
        return CaptureParams(
            robot_radius=jnp.asarray(self.robot_radius, jnp.float32),
            move=jnp.asarray(self.move, jnp.float32),
            u0=jnp.asarray(self.u0, jnp.float32),
            sigma2=jnp.asarray(self.sigma2, jnp.float32),
            flip_every=jnp.asarray(self.flip_every, jnp.int32),
            random_start_sign=jnp.asarray(self.random_start_sign, jnp.bool_),
        )


@struct.dataclass
class CaptureState:
    """One trial's state (all scalars)."""

    p: jnp.ndarray  # agent's horizontal position [m]
    x_r: jnp.ndarray  # robot's horizontal position [m]
    u: jnp.ndarray  # signed mean of the agent's next move [m]
    ydot: jnp.ndarray  # agent's last displacement / dt [m/s] (0 before its first move)
    k: jnp.ndarray  # decisions taken so far (int32)


@dataclass(frozen=True)
class CaptureTask:
    """Static (hashable) configuration of the capture task: geometry and meshes.

    ``n_steps`` = start_gap / (speed * dt) = 25 decisions per trial (derived, SPEC §2).
    The mesh is (chosen, SPEC §2): dx in [-1.05, 1.05] in 21 cells (the clipped edges are the
    robot's limit of sight), dy in 25 cells one per step (centred on the 25 gap values), ydot in
    [-3, 3] m/s in 6 cells.
    """

    start_gap: float = 1.0  # [m] agent starts this far above the robot's centre (paper)
    speed: float = 0.2  # v [m/s] (paper)
    dt: float = 0.2  # [s] between decisions (paper)
    dx_range: tuple[float, float] = (-1.05, 1.05)
    dx_cells: int = 21
    dy_cells: int = 25
    ydot_range: tuple[float, float] = (-3.0, 3.0)
    ydot_cells: int = 6
    name: str = field(default="capture", compare=False)

    n_actions = N_ACTIONS
    obs_names = ("dx", "dy", "ydot")
    layer_dims = (2, 3)  # layer 1 = (dx, dy); layer 2 = (dx, dy, ydot)  (paper)

    @property
    def step_gap(self) -> float:
        return self.speed * self.dt

    @property
    def n_steps(self) -> int:
        return int(round(self.start_gap / self.step_gap))

    @property
    def max_steps(self) -> int:
        return self.n_steps

    @property
    def mesh(self) -> Mesh:
        # dy takes the values start_gap - k * step_gap, k = 0..n_steps-1; the range
        # [step_gap / 2, start_gap + step_gap / 2] puts each of them at a cell centre when
        # dy_cells == n_steps (one cell a step), far from any edge.
        dy_low, dy_high = 0.5 * self.step_gap, self.start_gap + 0.5 * self.step_gap
        return Mesh(
            low=(self.dx_range[0], dy_low, self.ydot_range[0]),
            high=(self.dx_range[1], dy_high, self.ydot_range[1]),
            cells=(self.dx_cells, self.dy_cells, self.ydot_cells),
            names=self.obs_names,
        )

    # -- dynamics ---------------------------------------------------------------------------

    def reset_from_noise(self, sign_noise, params: CaptureParams) -> CaptureState:
        """Start of a trial; ``sign_noise`` is one standard normal whose sign is the sign of u."""
        sign = jnp.where(params.random_start_sign & (sign_noise < 0), -1.0, 1.0)
        z = jnp.float32(0.0)
        return CaptureState(p=z, x_r=z, u=sign * params.u0, ydot=z, k=jnp.int32(0))

    def step_from_noise(self, state: CaptureState, action, z, params: CaptureParams):
        """One decision with the agent's standard-normal draw ``z``.

        Returns ``(state, reward, done, success)``.
        """
        x_r = state.x_r + (action.astype(jnp.float32) - 1.0) * params.move
        disp = state.u + jnp.sqrt(params.sigma2) * z
        p = state.p + disp
        k = state.k + 1
        u = jnp.where(jax.lax.rem(k, params.flip_every) == 0, -state.u, state.u)  # k >= 1
        done = k >= self.n_steps
        success = done & (jnp.abs(p - x_r) <= params.robot_radius)
        reward = jnp.where(done, jnp.where(success, 1.0, -1.0), 0.0).astype(jnp.float32)
        new = CaptureState(p=p, x_r=x_r, u=u, ydot=disp * (1.0 / self.dt), k=k)
        return new, reward, done, success

    def features(self, state: CaptureState, params: CaptureParams) -> tuple:
        """The observation as a tuple of float32 scalars ``(dx, dy, ydot)``: elementwise, so
        the fused GPU kernel (:mod:`jaxattn.chunk_pallas`) evaluates it on a vector of runs."""
        dy = self.start_gap - state.k.astype(jnp.float32) * self.step_gap
        return tuple(jnp.asarray(x, jnp.float32) for x in (state.p - state.x_r, dy, state.ydot))

    def observe(self, state: CaptureState, params: CaptureParams) -> jnp.ndarray:
        """``(dx, dy, ydot)`` as float32 [3]: the stacked :meth:`features`."""
        return jnp.stack(self.features(state, params))

    def draw_trial(self, key, params: CaptureParams):
        """All randomness of one trial: ``(reset_noise [], step_noise [n_steps])``."""
        z = jax.random.normal(key, (self.n_steps + 1,), jnp.float32)
        return z[self.n_steps], z[: self.n_steps]

    # -- gymnax-style interface --------------------------------------------------------------

    def reset(self, key, params: CaptureParams):
        """``(obs, state)`` at the start of a trial."""
        state = self.reset_from_noise(jax.random.normal(key, (), jnp.float32), params)
        return self.observe(state, params), state

    def step(self, key, state: CaptureState, action, params: CaptureParams):
        """``(obs, state, reward, done, info)`` after one decision."""
        z = jax.random.normal(key, (), jnp.float32)
        state, reward, done, success = self.step_from_noise(state, action, z, params)
        return self.observe(state, params), state, reward, done, {"success": success}

    # -- the paper's reference policies (dotted lines of Fig. 3) -------------------------------

    @property
    def references(self):
        return {"reference1": reference1, "reference2": reference2}


def _follow(target, state: CaptureState, params: CaptureParams):
    """Move right if target - x_r > Delta/2, left if < -Delta/2, else stay."""
    err = target - state.x_r
    half = 0.5 * params.move
    return jnp.where(err > half, RIGHT, jnp.where(err < -half, LEFT, STAY)).astype(jnp.int32)


def reference1(state: CaptureState, params: CaptureParams):
    """Reference 1: follows y(t) (target = p); optimal if u never changed sign."""
    return _follow(state.p, state, params)


def reference2(state: CaptureState, params: CaptureParams):
    """Reference 2: knows the sign of u and follows y(t) + u (the mean of the next move)."""
    return _follow(state.p + state.u, state, params)


def n_steps_of(start_gap: float, speed: float, dt: float) -> int:
    """Decisions per trial for a given geometry (for validation)."""
    return int(round(start_gap / (speed * dt)))


__all__ = [
    "CaptureParams",
    "CaptureState",
    "CaptureTask",
    "N_ACTIONS",
    "reference1",
    "reference2",
    "n_steps_of",
]
