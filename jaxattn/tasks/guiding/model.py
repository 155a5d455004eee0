"""The arena's MuJoCo model: one geometry record, one MJCF string built from it, one MJX model.

Everything that both the physics and the exact 2-D sensing (``sensing.py``) need lives in
:class:`ArenaGeometry`, so the walls that the robots bump into are the walls that the camera and
the IR rays see. The MJCF is generated from it by :func:`arena_mjcf`.

Why the model is built this way (each choice was measured with ``benchmarks/arena.py`` on the
2-core CPU at 1,024 worlds; see ``docs/guiding.md`` for the figures):

* **Planar robots, no floor.** Each robot is slide x + slide y + hinge yaw. Nothing touches a
  floor, so there are no floor contacts at all (contacts were 85-90 % of an MJX step in the
  project's probe). Gravity is off: no joint moves along it.
* **Capsule hulls, plane walls, capsule cage.** A robot's 250 x 120 mm body is a horizontal
  capsule of radius 60 mm and total length 250 mm. The field walls are four planes and the cage
  walls are thin capsules, so every contact is capsule-plane or capsule-capsule, the two cheapest
  collision functions in MJX (boxes were about half as fast, and ``mjx.ray`` misses cylinders).
* **Explicit contact pairs only.** Every geom has ``contype = conaffinity = 0`` and the 15 pairs
  that can touch are listed: robot-robot, each robot with the 4 field walls and the 3 cage walls.
  The cage walls cannot touch each other or the field walls (they are static), the head spheres
  never leave the hull's footprint.
* **Frictionless contacts (condim 1).** The robots' traction comes from their velocity
  actuators; the hull sliding along a smooth wall needs no friction cone. One constraint row per
  contact instead of four keeps the solver small.
* **Velocity actuators, implicitfast.** Differential drive (forward speed v, turn rate w) is
  imposed by velocity servos on slide x, slide y and yaw with targets (v cos(yaw), v sin(yaw), w):
  the lateral target is 0, so the tracks do not slip sideways. Their force limits (4 N, 0.25 N m)
  are the traction of a 0.85 kg tracked robot at friction 0.5. ``implicitfast`` integrates the
  servos' damping implicitly, so the gains stay stable at any of the time steps we tried (the
  Euler integrator went NaN with stiff servos).
* **Newton solver, few iterations.** With at most a handful of active frictionless contacts the
  Newton solver converges in 1-2 iterations; ``iterations=2, ls_iterations=4`` (measured: more
  changes the trajectory by < 1e-4 m).
* **float32** everywhere (JAX's default; MJX runs float32 unless x64 is enabled).
* **Time step.** ``PhysicsConfig.timestep`` defaults to 0.05 s, chosen by measurement: the robots
  move at most 0.2 m/s (10 mm a step, less than the 10 mm cage-wall radius plus the 60 mm hull
  radius, so nothing tunnels), the servos have a 50 ms time constant handled implicitly, and the
  MJX trajectory stays within the CPU-MuJoCo tolerance of ``tests/test_guiding_physics.py``.
  Contact solref is clamped by MuJoCo to 2 time steps (0.1 s), i.e. soft contacts: a robot
  pushing a wall with its full 4 N sinks in by a few millimetres, which is harmless here.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import jax
import mujoco
from mujoco import mjx

__all__ = [
    "ArenaGeometry",
    "PhysicsConfig",
    "GEOMETRY",
    "arena_mjcf",
    "mj_model",
    "mjx_model",
    "QPOS",
    "CTRL",
]


@dataclasses.dataclass(frozen=True)
class ArenaGeometry:
    """Sizes of the arena and robots (metres, kilograms). All values (chosen) unless noted.

    The field is the square ``|x|, |y| <= field_half`` inside four walls. The cage is a pen of
    three walls against the field's top (+y) side, its opening facing the field centre: a back
    wall at ``y = cage_back`` from ``x = -cage_half_width`` to ``+cage_half_width`` and two side
    walls at ``x = +-cage_half_width`` from ``y = cage_front`` to ``cage_back``. The gap behind
    the back wall (``field_half - cage_back - wall_radius``) is narrower than a robot, so no
    robot can get behind the cage.
    """

    field_half: float = 0.8
    cage_half_width: float = 0.22
    cage_front: float = 0.35
    cage_back: float = 0.70
    wall_radius: float = 0.03
    field_wall_radius: float = 0.05
    # Robot body, Table I (paper): 250 x 120 mm; capsule of radius = half the width.
    hull_radius: float = 0.06
    hull_half_segment: float = 0.065  # 0.065 + 0.06 = 0.125 m = half the 250 mm length
    # Table I (paper): head 184.7 g, body front 370 g + back 300 g.
    head_mass: float = 0.1847
    body_mass: float = 0.67
    head_forward: float = 0.08  # neck / camera position on the body axis (chosen)
    height: float = 0.05  # z of every geom: the world is planar
    neck_limit: float = math.pi / 2  # neck yaw range +-90 deg (chosen)

    @property
    def total_mass(self) -> float:
        return self.head_mass + self.body_mass

    @property
    def cage_walls(self) -> tuple[tuple[tuple[float, float], tuple[float, float]], ...]:
        """The three cage walls as 2-D segments (back, left, right), thickness 2·wall_radius."""
        w, f, b = self.cage_half_width, self.cage_front, self.cage_back
        return (((-w, b), (w, b)), ((-w, f), (-w, b)), ((w, f), (w, b)))

    @property
    def cage_edges(self) -> tuple[tuple[float, float], tuple[float, float]]:
        """The cage's two vertical front edges (the ends of the side walls at the opening)."""
        w, f = self.cage_half_width, self.cage_front
        return ((-w, f), (w, f))

    @property
    def cage_centre(self) -> tuple[float, float]:
        return (0.0, 0.5 * (self.cage_front + self.cage_back))

    @property
    def cage_interior(self) -> tuple[float, float, float, float]:
        """(x_lo, x_hi, y_lo, y_hi) of the region that counts as inside the cage."""
        r = self.wall_radius
        w = self.cage_half_width - r
        return (-w, w, self.cage_front, self.cage_back - r)


@dataclasses.dataclass(frozen=True)
class PhysicsConfig:
    """Solver settings; hashable, so one MJX model is built per distinct config."""

    timestep: float = 0.05
    iterations: int = 3
    ls_iterations: int = 2
    max_contact_points: int = 4
    solver: str = "Newton"
    integrator: str = "implicitfast"
    drive_kv: float = 17.0  # N/(m/s): 0.85 kg / 17 = 50 ms time constant
    drive_force: float = 4.0  # N: traction of 0.85 kg at friction 0.5
    turn_kv: float = 0.12  # N m/(rad/s): ~50 ms with the yaw inertia below
    turn_torque: float = 0.25  # N m: traction times half the body width
    neck_kp: float = 0.2  # N m/rad
    neck_kv: float = 0.04  # critical damping with the neck's armature
    neck_armature: float = 0.002
    yaw_armature: float = 0.001
    solref_timeconst: float = 0.1
    solref_dampratio: float = 1.0
    refsafe: bool = True
    solimp: str = "0.9 0.95 0.001 0.5 2"


GEOMETRY = ArenaGeometry()

# Layout of qpos / qvel and ctrl (fixed by the joint and actuator order in ``arena_mjcf``).
QPOS = {"guide_x": 0, "guide_y": 1, "guide_yaw": 2, "neck": 3, "other_x": 4, "other_y": 5,
        "other_yaw": 6}  # fmt: skip
CTRL = {"guide_vx": 0, "guide_vy": 1, "guide_w": 2, "neck": 3, "other_vx": 4, "other_vy": 5,
        "other_w": 6}  # fmt: skip


def _robot(name: str, g: ArenaGeometry, p: PhysicsConfig, neck: bool, rgba: str) -> str:
    half = g.hull_half_segment
    # Yaw inertia of the body as a 250 x 120 mm plate plus the head at head_forward.
    izz = g.body_mass * (0.25**2 + 0.12**2) / 12.0
    head = f'<geom name="{name}_head" type="sphere" size="0.03" pos="0 0 0.03" mass="{g.head_mass}" contype="0" conaffinity="0" group="1" rgba="0.9 0.9 0.9 1"/>'  # noqa: E501
    if neck:
        head = (
            f'<body name="{name}_neck" pos="{g.head_forward} 0 0">'
            f'<joint name="{name}_neck" type="hinge" axis="0 0 1" limited="false" '
            f'armature="{p.neck_armature}"/>{head}'
            f'<site name="{name}_camera" pos="0 0 0.03"/></body>'
        )
    else:
        head = f'<body name="{name}_neck" pos="{g.head_forward} 0 0">{head}</body>'
    return f"""
    <body name="{name}" pos="0 0 {g.height}">
      <joint name="{name}_x" type="slide" axis="1 0 0"/>
      <joint name="{name}_y" type="slide" axis="0 1 0"/>
      <joint name="{name}_yaw" type="hinge" axis="0 0 1" armature="{p.yaw_armature}"/>
      <inertial pos="0 0 0" mass="{g.body_mass}" diaginertia="{izz / 2} {izz / 2} {izz}"/>
      <geom name="{name}_hull" type="capsule" fromto="{-half} 0 0 {half} 0 0"
            size="{g.hull_radius}" mass="0" contype="0" conaffinity="0" rgba="{rgba}"/>
      {head}
    </body>"""


def arena_mjcf(geometry: ArenaGeometry = GEOMETRY, physics: PhysicsConfig = PhysicsConfig()) -> str:
    """The MJCF of the arena with its two robots, ``guide`` (with neck and camera) and ``other``."""
    g, p = geometry, physics
    h, z, r = g.field_half, g.height, g.wall_radius
    # Field walls: thick capsules whose inner surface is the line |x| = h or |y| = h. A
    # capsule-capsule contact is one point per pair (a capsule on a plane gives two, and a hull
    # lying parallel to a wall then gets two equal constraints that one Newton iteration
    # overshoots by an order of magnitude, measured).
    R = g.field_wall_radius
    c = e = round(h + R, 6)  # centre-line offset and half length (reaching past the corners)
    planes = {
        "wall_east": (f"{c} {-e} {z} {c} {e} {z}"),
        "wall_west": (f"{-c} {-e} {z} {-c} {e} {z}"),
        "wall_north": (f"{-e} {c} {z} {e} {c} {z}"),
        "wall_south": (f"{-e} {-c} {z} {e} {-c} {z}"),
    }
    walls = "\n".join(
        f'    <geom name="{n}" type="capsule" fromto="{ft}" size="{R}" '
        f'contype="0" conaffinity="0" material="wall"/>'
        for n, ft in planes.items()
    )
    cage_names = ("cage_back", "cage_left", "cage_right")
    cage = "\n".join(
        f'    <geom name="{n}" type="capsule" fromto="{a[0]} {a[1]} {z} {b[0]} {b[1]} {z}" '
        f'size="{r}" contype="0" conaffinity="0" material="wall"/>'
        for n, (a, b) in zip(cage_names, g.cage_walls, strict=True)
    )
    pairs = ['<pair geom1="guide_hull" geom2="other_hull"/>']
    for robot in ("guide", "other"):
        for wall in (*planes, *cage_names):
            pairs.append(f'<pair geom1="{robot}_hull" geom2="{wall}"/>')
    actuators = []
    for robot in ("guide", "other"):
        for axis in ("x", "y"):
            actuators.append(
                f'<velocity name="{robot}_v{axis}" joint="{robot}_{axis}" kv="{p.drive_kv}" '
                f'ctrlrange="-1 1" forcerange="{-p.drive_force} {p.drive_force}"/>'
            )
        actuators.append(
            f'<velocity name="{robot}_w" joint="{robot}_yaw" kv="{p.turn_kv}" '
            f'ctrlrange="-4 4" forcerange="{-p.turn_torque} {p.turn_torque}"/>'
        )
        if robot == "guide":
            actuators.append(
                f'<position name="guide_neck" joint="guide_neck" kp="{p.neck_kp}" '
                f'kv="{p.neck_kv}" ctrlrange="{-g.neck_limit} {g.neck_limit}"/>'
            )
    solref = f"{p.solref_timeconst} {p.solref_dampratio}"
    return f"""<mujoco model="jaxattn_guiding">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{p.timestep}" integrator="{p.integrator}" solver="{p.solver}"
          iterations="{p.iterations}" ls_iterations="{p.ls_iterations}" gravity="0 0 0"
          cone="pyramidal" jacobian="dense">
    <flag refsafe="{"enable" if p.refsafe else "disable"}"/>
  </option>
  <default>
    <geom condim="1" solref="{solref}" solimp="{p.solimp}"/>
    <pair condim="1" solref="{solref}" solimp="{p.solimp}"/>
  </default>
  <custom>
    <!-- MJX only (C MuJoCo ignores it): keep the max_contact_points most penetrating contacts
         of the 23 candidate points for the solver. -->
    <numeric name="max_contact_points" data="{p.max_contact_points}"/>
  </custom>
  <asset>
    <!-- mjx.ray fails on a model without any material (PERFORMANCE.md): keep one. -->
    <material name="wall" rgba="0.5 0.4 0.3 1"/>
  </asset>
  <worldbody>
{walls}
{cage}
{_robot("guide", g, p, neck=True, rgba="0.2 0.4 0.9 1")}
{_robot("other", g, p, neck=False, rgba="0.9 0.3 0.2 1")}
  </worldbody>
  <contact>
    {chr(10).join("    " + x for x in pairs).strip()}
  </contact>
  <actuator>
    {chr(10).join("    " + x for x in actuators).strip()}
  </actuator>
</mujoco>
"""


@functools.lru_cache(maxsize=8)
def mj_model(
    geometry: ArenaGeometry = GEOMETRY, physics: PhysicsConfig = PhysicsConfig()
) -> mujoco.MjModel:
    """The compiled C model (cached: the MJCF is parsed once per configuration)."""
    model = mujoco.MjModel.from_xml_string(arena_mjcf(geometry, physics))
    names = [model.joint(i).name for i in range(model.njnt)]
    expected = ["guide_x", "guide_y", "guide_yaw", "guide_neck", "other_x", "other_y", "other_yaw"]
    if names != expected:
        raise AssertionError(f"joint order changed: {names}")
    return model


@functools.lru_cache(maxsize=8)
def mjx_model(geometry: ArenaGeometry = GEOMETRY, physics: PhysicsConfig = PhysicsConfig()):
    """The same model put on the default JAX device with the pure-JAX MJX implementation.

    Cached, and built eagerly even when first asked for inside a trace, so that the cached
    arrays are concrete constants and never leaked tracers.
    """
    with jax.ensure_compile_time_eval():
        return mjx.put_model(mj_model(geometry, physics), impl="jax")
