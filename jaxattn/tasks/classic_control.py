"""gymnax's classic-control tasks with the paper's layer split (§V.B): positions, then velocities.

Each :class:`EnvSpec` names a gymnax environment, the order of its observation entries (layer
1's positions first, then the velocities layer 2 adds), the mesh ranges and cells, and what an
episode's success is:

=============  ==========================  ===================================  ===============
environment    layer 1 (positions)         layer 2 adds (velocities)            success
=============  ==========================  ===================================  ===============
MountainCar    x                           x-dot                                goal reached
CartPole       x, theta                    x-dot, theta-dot                     500 steps up
Acrobot        cos/sin of both angles      both angular velocities              goal reached
=============  ==========================  ===================================  ===============

How the ranges and cells were chosen (README, "Does attention depth generalise?"; the rule was
fixed before any learner was compared):

* a position's range is where the environment bounds it or ends the episode (MountainCar
  [-1.2, 0.6], CartPole |x| <= 2.4 and |theta| <= 12 deg, Acrobot's cos/sin [-1, 1]);
* a velocity's range is symmetric, +-(the 99th percentile of |v| visited by the uniformly random
  policy, 20 runs of 5,000 steps, rounded up to two significant digits); values beyond it
  clip into the edge cells;
* every dimension of an environment has the same number of cells ``n``, the smallest of
  :data:`CELL_LADDER` at which the better single-layer learner (``sarsa1`` or ``sarsa2``) learns
  at all: its set-mean return over the last 10 % of 2,000 episodes exceeds that over the first
  10 % by more than 3 standard errors (20 sets, the capture task's learner parameters). The
  first rung, 4, passed on all three environments.

Importing this module does not import gymnax; :func:`make` does.
"""

from __future__ import annotations

from dataclasses import dataclass

from jaxattn.core.mesh import StateMesh
from jaxattn.tasks.gymnax_task import GymnaxTask

CELL_LADDER = (4, 6, 8, 10)
THETA_LIMIT = 12 * 2 * 3.141592653589793 / 360  # CartPole's termination angle [rad]


@dataclass(frozen=True)
class EnvSpec:
    """A gymnax environment with its layer split and mesh (static configuration)."""

    gymnax_id: str
    order: tuple[int, ...]  # gymnax observation indices in mesh order
    names: tuple[str, ...]
    low: tuple[float, ...]
    high: tuple[float, ...]
    n_positions: int  # layer 1's dimensions; layer 2 has all of them
    success_on: str
    cells: int  # per dimension
    success_label: str

    def mesh(self, cells: int | None = None) -> StateMesh:
        n = self.cells if cells is None else cells
        return StateMesh(self.low, self.high, (n,) * len(self.order), self.names)


ENVIRONMENTS: dict[str, EnvSpec] = {
    "mountaincar": EnvSpec(
        gymnax_id="MountainCar-v0",
        order=(0, 1),
        names=("x", "x_dot"),
        low=(-1.2, -0.02),
        high=(0.6, 0.02),
        n_positions=1,
        success_on="terminated",
        cells=4,
        success_label="goal reached within 200 steps",
    ),
    "cartpole": EnvSpec(
        gymnax_id="CartPole-v1",
        order=(0, 2, 1, 3),
        names=("x", "theta", "x_dot", "theta_dot"),
        low=(-2.4, -THETA_LIMIT, -1.6, -2.3),
        high=(2.4, THETA_LIMIT, 1.6, 2.3),
        n_positions=2,
        success_on="time_limit",
        cells=4,
        success_label="pole up for 500 steps",
    ),
    "acrobot": EnvSpec(
        gymnax_id="Acrobot-v1",
        order=(0, 1, 2, 3, 4, 5),
        names=("cos1", "sin1", "cos2", "sin2", "omega1", "omega2"),
        low=(-1.0, -1.0, -1.0, -1.0, -3.3, -5.5),
        high=(1.0, 1.0, 1.0, 1.0, 3.3, 5.5),
        n_positions=4,
        success_on="terminated",
        cells=4,
        success_label="goal reached within 500 steps",
    ),
}


def make(name: str, cells: int | None = None, env_params=None) -> tuple[GymnaxTask, object]:
    """``(task, traced env params)`` of one of :data:`ENVIRONMENTS` (imports gymnax)."""
    import gymnax

    spec = ENVIRONMENTS[name]
    env, default = gymnax.make(spec.gymnax_id)
    env_params = default if env_params is None else env_params
    task = GymnaxTask(
        env=env,
        mesh=spec.mesh(cells),
        order=spec.order,
        layer_dims=(spec.n_positions, len(spec.order)),
        max_steps=int(env_params.max_steps_in_episode),
        success_on=spec.success_on,
        name=name,
    )
    return task, task.params(env_params)
