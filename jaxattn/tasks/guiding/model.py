"""The arena's MuJoCo model: one geometry record, one MJCF string built from it, one MJX model.

Everything that both the physics and the exact 2-D sensing (``sensing.py``) need lives in
:class:`ArenaGeometry`, so the walls that the robots bump into are the walls that the camera and
the IR rays see. The MJCF is generated from it by :func:`arena_mjcf`.

Why the model is built this way (each choice measured with MJX 3.17 / jax 0.10.2, mostly at
1,024 worlds; docs/results/guiding.md has the arena's figures):

* **Planar robots, no floor.** Each robot is slide x + slide y + hinge yaw. Nothing touches a
  floor, so there are no floor contacts (contacts were 85-90 % of an MJX step in the project's
  probe; with no contacts at all the step ran about 2.5x faster). Gravity is off: no joint moves
  along it.
* **Capsules only.** A robot's 250 x 120 mm body is a horizontal capsule of radius 60 mm and
  total length 250 mm; the four field walls and the three cage walls are capsules too, so every
  contact is capsule-capsule, one contact point per pair in MJX. Boxes were about half as fast
  and ``mjx.ray`` misses cylinders. Planes as field walls were tried: a
  plane-capsule pair gives two contact points, and a hull lying along a wall then got two equal
  constraints.
* **Explicit contact pairs only.** Every geom has ``contype = conaffinity = 0`` and the 15 pairs
  that can touch are listed: robot-robot and each robot with the 4 field walls and the 3 cage
  walls. Static walls never touch each other and the head spheres stay inside the hull's
  footprint. ``max_contact_points = 4`` hands only the 4 deepest of the 15 candidate contacts to
  the solver (at most 3-4 are ever active together: a robot in a corner plus a robot-robot
  contact); measured 1.4x faster than all 15 at 1,024 worlds.
* **Frictionless contacts (condim 1).** Traction comes from the velocity actuators; a hull
  sliding along a smooth wall needs no friction cone. One constraint row per contact instead of
  four: condim 3 was 1.8x slower.
* **Velocity actuators.** Differential drive (forward speed v, turn rate w) is imposed by
  velocity servos on slide x, slide y and yaw with targets (v cos(yaw), v sin(yaw), w) recomputed
  every physics step: the lateral target is 0, so the tracks do not slip sideways. The gains give
  a 50 ms time constant; the force limits (4 N, 0.25 N m) are the traction of a 0.85 kg tracked
  robot at friction 0.5. The neck is a position servo.
* **implicitfast, Newton, 3 iterations, 2 line-search steps.** Measured in a stress test (1,024
  worlds driven into walls, corners and each other for 8 s with random commands): one or two
  Newton iterations left the solver unconverged in contact and robots bounced off walls at up to
  10x their commanded speed (C MuJoCo did the same with one iteration); three iterations
  brought that to 4 of 1,024 worlds briefly above 0.5 m/s, none above 2 m/s and none through a
  wall. The Euler integrator needed as many iterations in MJX and was not faster.
* **float32** everywhere (JAX's default; MJX runs float32 unless x64 is enabled). MJX stays
  within micrometres of C MuJoCo (float64) over 4 s with contacts
  (``tests/test_guiding_physics.py``).
* **Time step 0.05 s** (``PhysicsConfig.timestep``). The robots move at most 0.2 m/s, 10 mm a
  step, far less than the 60 mm hull radius and the 30 mm cage-wall radius, so nothing tunnels.
  Against a reference at 1 ms, 0.05 s kept the trajectories of a wall-pushing and a robot-pushing
  scenario within 5-8 mm over 5 s; 0.1 s forced contacts so soft (MuJoCo keeps the contact time
  constant at least 2 time steps) that a pushing robot sank 3.4 cm into a wall. With the contact
  time constant at its floor of 0.1 s a robot pushing a wall with its full 4 N sinks in by about
  2.4 cm, so the cage walls are 60 mm thick: a hull never reaches a wall's centre line.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import io
import math

import jax
import mujoco

# mujoco.mjx prints "Failed to import warp" to stdout when the optional NVIDIA Warp backend is
# absent; the library never prints, so that one import runs with stdout captured.
with contextlib.redirect_stdout(io.StringIO()):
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
    max_contact_points: int = 4  # <= 0: all 15 contact candidates go to the solver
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
    custom = ""
    if p.max_contact_points > 0:
        # MJX only (C MuJoCo ignores it): the solver gets the deepest contacts of the 15.
        custom = (
            "  <custom>\n"
            f'    <numeric name="max_contact_points" data="{p.max_contact_points}"/>\n'
            "  </custom>\n"
        )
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
{custom}  <asset>
    <!-- mjx.ray fails on a model without any material: keep one. -->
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
    """The same model put on this process's first JAX device with the pure-JAX MJX
    implementation (MJX's default, ``jax.devices()[0]``, belongs to process 0 alone in a
    multi-process run).

    Cached, and built eagerly even when first asked for inside a trace, so that the cached
    arrays are concrete constants and never leaked tracers.
    """
    with jax.ensure_compile_time_eval():
        model = mj_model(geometry, physics)
        return mjx.put_model(model, impl="jax", device=jax.local_devices()[0])
