"""The capture task of the paper (§III, Fig. 2), as pure jittable functions.

A robot (a half circle of radius R) closes the vertical gap to an agent at speed ``v``, one
decision every ``dt``; it moves left / stays / moves right by ``delta``. The agent random-walks
horizontally, ``p += N(u, sigma2)`` (paper eq. 6), with the sign of ``u`` flipping every
``flip_every`` = n steps: the hidden rule a deep (velocity-aware) learner can exploit. The flips
fall where ``(moves so far + phase) mod n == 0``, the phase uniform in {0, ..., n - 1} once per
trial (docs/spec.md §2.1; n = 1 is the paper's rule).

Order inside step k = 0..T-1 (docs/spec.md §2): observe s_k, choose a_k, move the robot, move the
agent, flip u when due, shrink the gap. After step T-1 the gap is 0 and the trial ends with reward
+1 if ``|p - x_r| <= R`` (capture) else -1; every other step gives 0.

Observation: ``(dx, dy, ydot)`` = (p - x_r, remaining gap, the agent's last displacement / dt); a
task built for three layers (``n_layers=3``, docs/spec.md §2.1) adds ``ydot_prev``, the displacement
before the last one / dt (0 until the agent has moved twice), and one built for one layer sees only
``(dx, dy)``.

Two interfaces:
  * gymnax style, ``reset(key, params)`` / ``step(key, state, action, params)``;
  * bulk randomness for the trainer: :meth:`CaptureTask.draw_trial` draws a whole trial's noise
    in one call, and ``reset_from_noise`` / ``step_from_noise`` consume it. Both styles run the
    same dynamics code.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import jax
import jax.numpy as jnp
import numpy as np

from jaxattn.core import checks
from jaxattn.core import defaults as D
from jaxattn.core.mesh import StateMesh

LEFT, STAY, RIGHT = 0, 1, 2
N_ACTIONS = 3


def _pytree_dataclass(cls):
    """A frozen dataclass whose fields are pytree leaves, with ``replace``: what
    ``flax.struct.dataclass`` makes (the other tasks use it), from JAX alone: the capture task
    is the GPU fast path, whose command does not pay for importing flax (and flax.linen)."""
    cls = dataclass(frozen=True)(cls)
    cls.replace = dataclasses.replace  # a method: replace(self, **changes)
    return jax.tree_util.register_dataclass(cls)


@_pytree_dataclass
class CaptureParams:
    """Traced task parameters (vmappable; sweeps batch over them). Defaults: docs/spec.md §2."""

    robot_radius: jnp.ndarray = D.CAPTURE_PARAMS["robot_radius"]  # R [m]
    move: jnp.ndarray = D.CAPTURE_PARAMS["move"]  # Delta [m], the robot's move per action
    u0: jnp.ndarray = D.CAPTURE_PARAMS["u0"]  # |u| [m], mean of the agent's move
    sigma2: jnp.ndarray = D.CAPTURE_PARAMS["sigma2"]  # sigma^2 [m^2], its variance
    flip_every: jnp.ndarray = D.CAPTURE_PARAMS["flip_every"]  # n (docs/spec.md §2.1)
    random_start_sign: jnp.ndarray = D.CAPTURE_PARAMS["random_start_sign"]  # sign of u at start

    def as_numpy(self) -> CaptureParams:
        """The same values as NumPy arrays of :meth:`as_arrays`' dtypes (no device work)."""
        return self._cast(np.asarray)

    def as_arrays(self) -> CaptureParams:
        return self._cast(jnp.asarray)

    def _cast(self, asarray) -> CaptureParams:
        return CaptureParams(**{k: asarray(getattr(self, k), dt) for k, dt in _DTYPES.items()})


_DTYPES = {"robot_radius": np.float32, "move": np.float32, "u0": np.float32,
           "sigma2": np.float32, "flip_every": np.int32, "random_start_sign": np.bool_}  # fmt: skip


@_pytree_dataclass
class CaptureState:
    """One trial's state (all scalars)."""

    p: jnp.ndarray  # agent's horizontal position [m]
    x_r: jnp.ndarray  # robot's horizontal position [m]
    u: jnp.ndarray  # signed mean of the agent's next move [m]
    ydot: jnp.ndarray  # agent's last displacement / dt [m/s] (0 before its first move)
    ydot_prev: jnp.ndarray  # the displacement before the last one / dt [m/s] (0 until 2 moves)
    k: jnp.ndarray  # decisions taken so far (int32)
    # (k + phi) mod n, phi in {0, ..., n - 1} the trial's flip phase: u flips after a move that
    # brings it to 0 (int32; counted up a move at a time, so a step divides nothing)
    clock: jnp.ndarray


@dataclass(frozen=True)
class CaptureTask:
    """Static (hashable) configuration of the capture task: geometry and meshes.

    ``n_steps`` = start_gap / (speed * dt) = 25 decisions per trial (derived, docs/spec.md §2).
    The mesh is (chosen, docs/spec.md §2): dx in [-1.05, 1.05] in 21 cells (the clipped edges are
    the robot's limit of sight), dy in 25 cells one per step (centred on the 25 gap values), ydot in
    [-3, 3] m/s in 6 cells; ydot_prev (three layers only) like ydot (docs/spec.md §2.1).

    ``n_layers`` (1, 2 or 3) is the number of nested layers the task's observation serves:
    layer 1 = (dx, dy), layer 2 = (dx, dy, ydot) (paper), layer 3 = (dx, dy, ydot, ydot_prev).
    """

    start_gap: float = D.CAPTURE_TASK["start_gap"]  # [m] the agent's start above the robot
    speed: float = D.CAPTURE_TASK["speed"]  # v [m/s]
    dt: float = D.CAPTURE_TASK["dt"]  # [s] between decisions
    dx_range: tuple[float, float] = D.CAPTURE_TASK["dx_range"]
    dx_cells: int = D.CAPTURE_TASK["dx_cells"]
    dy_cells: int = D.CAPTURE_TASK["dy_cells"]
    ydot_range: tuple[float, float] = D.CAPTURE_TASK["ydot_range"]
    ydot_cells: int = D.CAPTURE_TASK["ydot_cells"]
    n_layers: int = 2
    name: str = field(default="capture", compare=False)

    n_actions = N_ACTIONS
    param_rules = checks.CAPTURE  # CaptureParams' rules, the command's too (jaxattn.core.checks)

    def __post_init__(self):
        if self.n_layers not in (1, 2, 3):
            raise ValueError(f"capture: n_layers = {self.n_layers} must be 1, 2 or 3")

    @property
    def obs_names(self) -> tuple[str, ...]:
        return ("dx", "dy", "ydot", "ydot_prev")[: self.n_layers + 1]

    @property
    def layer_dims(self) -> tuple[int, ...]:
        """Leading observation dimensions of each layer: (2,), (2, 3) (paper) or (2, 3, 4)."""
        return tuple(range(2, self.n_layers + 2))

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
    def mesh(self) -> StateMesh:
        # dy takes the values start_gap - k * step_gap, k = 0..n_steps-1; the range
        # [step_gap / 2, start_gap + step_gap / 2] puts each of them at a cell centre when
        # dy_cells == n_steps (one cell a step), far from any edge.
        dy_low, dy_high = 0.5 * self.step_gap, self.start_gap + 0.5 * self.step_gap
        d = self.n_layers + 1  # ydot_prev is meshed like ydot
        return StateMesh(
            low=(self.dx_range[0], dy_low, self.ydot_range[0], self.ydot_range[0])[:d],
            high=(self.dx_range[1], dy_high, self.ydot_range[1], self.ydot_range[1])[:d],
            cells=(self.dx_cells, self.dy_cells, self.ydot_cells, self.ydot_cells)[:d],
            names=self.obs_names,
        )

    # -- dynamics ---------------------------------------------------------------------------

    def reset_from_noise(self, reset_noise, params: CaptureParams) -> CaptureState:
        """Start of a trial from ``reset_noise = (sign_noise, phase)``: one standard normal whose
        sign is the sign of u, and the flip phase (int32 in {0, ..., n - 1}, docs/spec.md §2.1)."""
        sign_noise, phase = reset_noise
        sign = jnp.where(params.random_start_sign & (sign_noise < 0), -1.0, 1.0)
        z = jnp.float32(0.0)
        return CaptureState(
            p=z,
            x_r=z,
            u=sign * params.u0,
            ydot=z,
            ydot_prev=z,
            k=jnp.int32(0),
            clock=jnp.asarray(phase, jnp.int32),
        )

    def step_from_noise(self, state: CaptureState, action, z, params: CaptureParams):
        """One decision with the agent's standard-normal draw ``z``.

        Returns ``(state, reward, done, success)``.
        """
        x_r = state.x_r + (action.astype(jnp.float32) - 1.0) * params.move
        disp = state.u + jnp.sqrt(params.sigma2) * z
        p = state.p + disp
        k = state.k + 1
        # (k + phase) mod n == 0, the clock counted up from the phase (0 <= phase < n)
        clock = state.clock + 1
        clock = jnp.where(clock >= params.flip_every, 0, clock)
        flip = clock == 0
        u = jnp.where(flip, -state.u, state.u)
        done = k >= self.n_steps
        success = done & (jnp.abs(p - x_r) <= params.robot_radius)
        reward = jnp.where(done, jnp.where(success, 1.0, -1.0), 0.0).astype(jnp.float32)
        new = CaptureState(
            p=p,
            x_r=x_r,
            u=u,
            ydot=disp * (1.0 / self.dt),
            ydot_prev=state.ydot,
            k=k,
            clock=clock,
        )
        return new, reward, done, success

    def features(self, state: CaptureState, params: CaptureParams) -> tuple:
        """The observation as a tuple of float32 scalars ``(dx, dy, ydot)`` (``+ (ydot_prev,)``
        with three layers, ``(dx, dy)`` with one): elementwise, so the fused GPU kernel
        (:mod:`jaxattn.trainer.chunk_pallas`) evaluates it on a vector of runs."""
        dy = self.start_gap - state.k.astype(jnp.float32) * self.step_gap
        values = (state.p - state.x_r, dy, state.ydot, state.ydot_prev)[: self.n_layers + 1]
        return tuple(jnp.asarray(x, jnp.float32) for x in values)

    def observe(self, state: CaptureState, params: CaptureParams) -> jnp.ndarray:
        """The stacked :meth:`features`: float32 [n_layers + 1]."""
        return jnp.stack(self.features(state, params))

    def draw_trial(self, key, params: CaptureParams):
        """All randomness of one trial: ``((sign_noise [], phase []), step_noise [n_steps])``.

        The normals are those of the paper's task (the last one's sign is u's starting sign);
        the flip phase is uniform in {0, ..., n - 1} from a key of its own, so the normals do
        not depend on n (and n = 1, phase 0, computes what the paper's rule computes)."""
        z = jax.random.normal(key, (self.n_steps + 1,), jnp.float32)
        return (z[self.n_steps], self._phase(key, params)), z[: self.n_steps]

    @staticmethod
    def _phase(key, params: CaptureParams):
        """The flip phase of a trial: int32 uniform in {0, ..., n - 1} (docs/spec.md §2.1)."""
        n = jnp.asarray(params.flip_every, jnp.int32)
        return jax.random.randint(jax.random.fold_in(key, 1), (), 0, n, jnp.int32)

    # -- gymnax-style interface --------------------------------------------------------------

    def reset(self, key, params: CaptureParams):
        """``(obs, state)`` at the start of a trial."""
        sign_noise = jax.random.normal(key, (), jnp.float32)
        state = self.reset_from_noise((sign_noise, self._phase(key, params)), params)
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
