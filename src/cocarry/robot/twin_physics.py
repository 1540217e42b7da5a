"""The robots' physics twin: two differential-drive bases carrying the table, in MuJoCo.

The only module that imports ``mujoco``. It builds an MJCF model in code from a planner scenario
laid on the floor by the calibration (:meth:`cocarry.robot.calibration.Calibration.floor_layout`:
the goal, box obstacles and the fence, metres) and steps it:

- **Bases**: two LoCoBot-like bases, each a Kobuki (0.35 m across, wheels of 0.035 m radius
  0.23 m apart, a front and a rear caster, 0.7 m/s top speed; :class:`BaseSpec`). A base is
  driven by a commanded twist (:meth:`TwinPhysics.set_twist`: ``linear`` m/s along its heading,
  ``angular`` rad/s counter-clockwise), turned into the two wheel speeds of a differential drive
  and scaled down together (keeping the curvature) so that neither wheel passes its speed limit.
  Each wheel is a MuJoCo velocity actuator with a torque limit; the wheels hold the floor by
  rubber-on-floor friction, the casters are frictionless.
- **Table**: the simulator's footprint (:mod:`cocarry.sim.footprint`: the human's disc, the
  body, the robot's triangle) scaled to metres, 0.025 m thick, 3 kg, carried at 0.45 m. The
  robot's base holds the end the triangle points to (table frame +x), the human's base the disc
  end, each at ``handle_offset_m`` from the table centre, facing along the table axis the way
  the bridge assumes (:data:`cocarry.robot.admittance.BASE_FACING_RAD`, added to the table's
  yaw).
- **Compliant joint** (the arm's wrist, :class:`GripSpec`): between each base and the table sits a
  gripper on three sprung, damped joints relative to its base, a slide along the base's heading,
  a lateral slide (both 300 N/m, 30 N s/m, +-0.1 m of reach) and a yaw hinge (2 N m/rad, 0.2 N m s
  /rad, +-1.2 rad); the table is welded to both grippers. The table's weight rests on the arms.

Frames and units: the floor frame, metres, x and y on the floor and z up; a pose is ``[x, y, yaw]``
with yaw counter-clockwise from floor +x seen from above (the convention of
:mod:`cocarry.robot.transport`). The table's yaw is its +x axis (towards the robot's end).

Outcome (:meth:`TwinPhysics.outcome`), checked in this order: the simulator's exact 2-D test of
the table's pose mapped to planner coordinates by the calibration
(:func:`cocarry.sim.geometry.classify`: "success" when the footprint touches the goal, "obstacle"
or "wall" as in the simulator); "obstacle" when a base's chassis touches an obstacle in MuJoCo
(the simulator has no bases); "wall" when the table's centre or a handle leaves the fence (the
points the bridge keeps inside).

Offscreen rendering (:meth:`TwinPhysics.render`) uses ``mujoco.Renderer``. MuJoCo picks its GL
back end when it is imported, from ``MUJOCO_GL``; unless it is set, importing this module sets
it to ``egl`` when ``libEGL`` is on the system, else ``osmesa`` when ``libOSMesa`` is (Debian's
``libosmesa6``), else leaves it (GLFW, which needs a display). When no context can be made,
``render`` returns None and callers draw a top view with :mod:`cocarry.sim.render` instead.
"""

from __future__ import annotations

import ctypes.util
import math
import os
from dataclasses import dataclass
from typing import Any

import numpy as np

from cocarry.robot.admittance import BASE_FACING_RAD
from cocarry.robot.calibration import Calibration, FloorLayout
from cocarry.sim import footprint as fp
from cocarry.sim import geometry
from cocarry.sim.scenario import Scenario


def _pick_gl_backend() -> str | None:
    """The MUJOCO_GL to use (module docstring): the set one, else egl, else osmesa, else None."""
    if os.environ.get("MUJOCO_GL"):
        return os.environ["MUJOCO_GL"]
    for backend, library in (("egl", "EGL"), ("osmesa", "OSMesa")):
        if ctypes.util.find_library(library):
            os.environ["MUJOCO_GL"] = backend
            return backend
    return None


GL_BACKEND = _pick_gl_backend()  # what MuJoCo renders with here (reported by ``cocarry twin``)
import mujoco  # type: ignore[import-untyped]  # noqa: E402  (after MUJOCO_GL: read on import)

BASE_NAMES = ("robot", "human")  # the robot's base holds table +x, the human's table -x
TIMESTEP_S = 0.002  # MuJoCo step (500 Hz): stiff wheel contacts stay stable at this step
TABLE_HEIGHT_M = 0.45  # where the grippers hold the table (a LoCoBot arm, half raised)
TABLE_THICKNESS_M = 0.025
TABLE_MASS_KG = 3.0  # a light folding table
OBSTACLE_HEIGHT_M = 0.6  # taller than the carried table, so the table meets them too
FLOOR_FRICTION = (1.0, 0.005, 0.0001)  # sliding, torsional, rolling: rubber on a hard floor

CASTER_LIFT_M = 0.005  # casters ride this far above the floor: the drive wheels carry the base
FOLLOW_VIEW = (2.6, 90.0, -40.0)  # the "follow" camera: distance (m), azimuth, elevation (deg)
_FLOOR, _OBSTACLE, _TABLE, _CHASSIS = 1, 2, 4, 8  # collision bits (contype / conaffinity)


@dataclass(frozen=True)
class BaseSpec:
    """One base (defaults: a Kobuki's datasheet, with the LoCoBot's arm and mast on top).

    Attributes:
        radius_m: chassis radius (Kobuki: 351.5 mm across).
        height_m: chassis height (Kobuki: 0.109 m).
        mass_kg: base, arm, mast and camera (a LoCoBot WX250 is about 5 kg).
        wheel_radius_m: drive wheel radius (Kobuki: 0.035 m).
        wheel_separation_m: distance between the drive wheels (Kobuki: 0.230 m).
        max_speed_mps: top forward speed; the wheels' speed limit is this / wheel radius
            (Kobuki: 0.7 m/s, 20 rad/s).
        wheel_torque_nm: each wheel motor's torque limit (about half what the floor's grip
            allows under a loaded base, so the wheels accelerate hard but do not spin).
        wheel_gain: velocity actuator gain kv (N m per rad/s of speed error), standing in for
            the motor controller: a base turning in place against the arm's yaw spring keeps
            within about 15 % of its commanded rate over its first half radian.
    """

    radius_m: float = 0.176
    height_m: float = 0.109
    mass_kg: float = 5.0
    wheel_radius_m: float = 0.035
    wheel_separation_m: float = 0.23
    max_speed_mps: float = 0.7
    wheel_torque_nm: float = 0.6
    wheel_gain: float = 1.5

    @property
    def max_wheel_speed(self) -> float:
        """The wheels' speed limit (rad/s)."""
        return self.max_speed_mps / self.wheel_radius_m


@dataclass(frozen=True)
class GripSpec:
    """The compliant joint between a base and its end of the table (module docstring).

    Attributes:
        stiffness_npm: spring of the two slides (N/m): a 10 N pull moves the grip 3.3 cm.
        damping_nspm: their damping (N s/m): about 0.7 of critical for the 1.5 kg of table
            each grip carries.
        reach_m: each slide's travel either way (m), the arm's reach about its rest pose.
        yaw_stiffness: spring of the yaw hinge (N m/rad).
        yaw_damping: its damping (N m s/rad).
        yaw_range_rad: its travel either way (rad).
    """

    stiffness_npm: float = 300.0
    damping_nspm: float = 30.0
    reach_m: float = 0.1
    yaw_stiffness: float = 2.0
    yaw_damping: float = 0.2
    yaw_range_rad: float = 1.2


def _vec(values: Any) -> str:
    return " ".join(f"{float(v):.6g}" for v in np.ravel(values))


def _table_xml(cal: Calibration) -> tuple[str, str]:
    """The triangle's mesh asset and the table body's geoms: the footprint's three parts scaled
    to metres. The drawing's v axis points down the screen; on the floor it points to the
    table's right (-y) for an unmirrored calibration, to its left for a mirrored one."""
    s = 1.0 / cal.pixels_per_metre
    flip = np.array([1.0, -cal.yaw_sign])
    half_t = TABLE_THICKNESS_M / 2
    (disc_c,), disc_r = fp.TABLE_PARTS[0]
    bx0, bx1 = fp.BODY_X
    by0, by1 = fp.BODY_Y
    tri = np.array(fp.ROBOT_TRIANGLE) * flip * s
    tri_verts = np.concatenate([np.c_[tri, np.full(3, -half_t)], np.c_[tri, np.full(3, half_t)]])
    geoms = (
        f'<geom name="table_disc" type="cylinder" pos="{_vec([disc_c[0] * s, 0, 0])}" '
        f'size="{_vec([disc_r * s, half_t])}" rgba="1 0.55 0 1" class="table"/>\n'
        f'<geom name="table_body" type="box" pos="{_vec([(bx0 + bx1) / 2 * s, 0, 0])}" '
        f'size="{_vec([(bx1 - bx0) / 2 * s, (by1 - by0) / 2 * s, half_t])}" '
        f'rgba="0.59 0.44 0.3 1" class="table"/>\n'
        '<geom name="table_triangle" type="mesh" mesh="triangle" rgba="0.12 0.35 0.9 1" '
        'class="table"/>'
    )
    return f'<mesh name="triangle" vertex="{_vec(tri_verts)}"/>', geoms


def _base_xml(name: str, x: float, spec: BaseSpec, grip: GripSpec) -> str:
    """One base body at floor (x, 0), heading ``BASE_FACING_RAD[name]`` (the table at yaw 0):
    chassis, casters, wheels, mast and gripper."""
    r, wr = spec.radius_m, spec.wheel_radius_m
    half_sep = spec.wheel_separation_m / 2
    chassis_z = 0.02 + spec.height_m / 2
    caster_r = 0.015
    wheels = "\n".join(
        f'<body name="{name}_wheel_{side}" pos="0 {y:.6g} {wr:.6g}">'
        f'<joint name="{name}_wheel_{side}" type="hinge" axis="0 1 0" damping="0.001"/>'
        f'<geom type="cylinder" size="{wr:.6g} 0.011" zaxis="0 1 0" mass="0.15" '
        f'friction="{_vec(FLOOR_FRICTION)}" contype="0" conaffinity="{_FLOOR}" '
        f'condim="6" rgba="0.1 0.1 0.1 1"/></body>'
        for side, y in (("left", half_sep), ("right", -half_sep))
    )
    casters = "\n".join(
        f'<geom name="{name}_caster_{end}" type="sphere" size="{caster_r}" '
        f'pos="{cx * r * 0.75:.6g} 0 {caster_r + CASTER_LIFT_M}" mass="0.05" condim="1" '
        f'priority="1" contype="0" conaffinity="{_FLOOR}" rgba="0.3 0.3 0.3 1"/>'
        for end, cx in (("front", 1), ("rear", -1))
    )
    color = "0.12 0.35 0.9 1" if name == "robot" else "1 0.55 0 1"
    return f"""
<body name="{name}_base" pos="{x:.6g} 0 0" euler="0 0 {BASE_FACING_RAD[name]:.9g}">
  <freejoint name="{name}_free"/>
  <geom name="{name}_chassis" type="cylinder" size="{r:.6g} {spec.height_m / 2:.6g}"
        pos="0 0 {chassis_z:.6g}" mass="{spec.mass_kg:.6g}" contype="{_CHASSIS}"
        conaffinity="{_OBSTACLE | _CHASSIS}" rgba="0.25 0.25 0.28 1"/>
  <geom name="{name}_bumper" type="box" size="0.03 0.12 0.012" pos="{r - 0.03:.6g} 0 {
        chassis_z + spec.height_m / 2:.6g}" contype="0" conaffinity="0" mass="0" rgba="{color}"/>
  <geom name="{name}_mast" type="capsule" fromto="0 0 {chassis_z + spec.height_m / 2:.6g}
        0 0 {TABLE_HEIGHT_M - 0.03:.6g}" size="0.02" contype="0" conaffinity="0" mass="0"
        rgba="0.15 0.15 0.15 1"/>
  {casters}
  {wheels}
  <body name="{name}_grip" pos="0 0 {TABLE_HEIGHT_M:.6g}">
    <joint name="{name}_grip_x" type="slide" axis="1 0 0" stiffness="{grip.stiffness_npm:.6g}"
           damping="{grip.damping_nspm:.6g}" range="{-grip.reach_m:.6g} {grip.reach_m:.6g}"
           limited="true"/>
    <joint name="{name}_grip_y" type="slide" axis="0 1 0" stiffness="{grip.stiffness_npm:.6g}"
           damping="{grip.damping_nspm:.6g}" range="{-grip.reach_m:.6g} {grip.reach_m:.6g}"
           limited="true"/>
    <joint name="{name}_grip_yaw" type="hinge" axis="0 0 1" stiffness="{grip.yaw_stiffness:.6g}"
           damping="{grip.yaw_damping:.6g}"
           range="{-grip.yaw_range_rad:.6g} {grip.yaw_range_rad:.6g}" limited="true"/>
    <geom name="{name}_gripper" type="box" size="0.025 0.035 0.02" mass="0.3" contype="0"
          conaffinity="0" rgba="0.15 0.15 0.15 1"/>
  </body>
</body>"""


def build_mjcf(
    cal: Calibration,
    layout: FloorLayout,
    base: BaseSpec = BaseSpec(),
    grip: GripSpec = GripSpec(),
) -> str:
    """The twin's MJCF (a string) for one scenario on the floor (``cal.floor_layout``): floor,
    fence, goal, obstacles, two bases and the table, at the rest pose (table centre at the floor
    origin, yaw 0; :meth:`TwinPhysics.reset` moves it)."""
    h = cal.handle_offset_m
    metres_per_px = 1.0 / cal.pixels_per_metre
    length, width = (2 * e * metres_per_px for e in fp.DRAWING_HALF_EXTENTS)
    inertia = _box_inertia(TABLE_MASS_KG, length, width, TABLE_THICKNESS_M)
    mesh, table_geoms = _table_xml(cal)
    (x0, y0), (x1, y1) = layout.fence
    centre = np.array([(x0 + x1) / 2, (y0 + y1) / 2])
    extent = max(x1 - x0, y1 - y0)
    fence = "\n".join(
        f'<geom type="box" pos="{_vec([cx, cy, 0.001])}" size="{_vec([sx, sy, 0.001])}" '
        f'rgba="0.95 0.75 0.1 1" contype="0" conaffinity="0"/>'
        for cx, cy, sx, sy in (
            (centre[0], y0, (x1 - x0) / 2, 0.01),
            (centre[0], y1, (x1 - x0) / 2, 0.01),
            (x0, centre[1], 0.01, (y1 - y0) / 2),
            (x1, centre[1], 0.01, (y1 - y0) / 2),
        )
    )
    stroke_len = fp.GOAL_SIZE * math.sqrt(2.0) * metres_per_px / 2
    stroke_w = fp.GOAL_STROKE * metres_per_px / 2
    goal = "\n".join(
        f'<geom name="goal_{i}" type="box" pos="{_vec([*layout.goal, 0.002])}" '
        f'size="{_vec([stroke_len, stroke_w, 0.002])}" euler="0 0 {a:.6g}" '
        f'rgba="0.13 0.63 0.27 1" contype="0" conaffinity="0"/>'
        for i, a in enumerate((math.pi / 4, -math.pi / 4))
    )
    obstacles = "\n".join(
        f'<geom name="obstacle_{i}" type="box" '
        f'pos="{_vec([cx, cy, OBSTACLE_HEIGHT_M / 2])}" '
        f'size="{_vec([w / 2, hh / 2, OBSTACLE_HEIGHT_M / 2])}" contype="{_OBSTACLE}" '
        f'conaffinity="0" rgba="0.18 0.18 0.2 1"/>'
        for i, ((cx, cy), (w, hh)) in enumerate(
            zip(layout.obstacles, layout.obstacle_sizes, strict=True)
        )
    )
    return f"""
<mujoco model="cocarry-twin">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{TIMESTEP_S}" integrator="implicitfast" cone="elliptic"/>
  <visual><global offwidth="1280" offheight="960"/><quality shadowsize="1024"/></visual>
  <default>
    <default class="table">
      <geom contype="{_TABLE}" conaffinity="{_OBSTACLE}" density="0"/>
    </default>
  </default>
  <asset>
    {mesh}
    <texture name="sky" type="skybox" builtin="gradient" rgb1="0.93 0.95 0.98"
             rgb2="0.78 0.82 0.88" width="256" height="256"/>
    <texture name="grid" type="2d" builtin="checker" rgb1="0.92 0.92 0.9" rgb2="0.86 0.86 0.84"
             width="512" height="512"/>
    <material name="floor" texture="grid" texrepeat="{_vec([extent * 1.5, extent])}"
              texuniform="false"/>
  </asset>
  <worldbody>
    <light pos="{_vec([centre[0] - 1, centre[1] - 2, 6])}" dir="0.15 0.3 -1" directional="true"
           diffuse="0.6 0.6 0.6" specular="0.1 0.1 0.1"/>
    <camera name="overview" pos="{_vec([centre[0], centre[1] - extent * 0.62, extent * 0.6])}"
            xyaxes="1 0 0 0 0.7 0.71" fovy="52"/>
    <camera name="top" pos="{_vec([*centre, extent * 0.95])}" xyaxes="1 0 0 0 1 0"/>
    <geom name="floor" type="plane" size="{_vec([extent * 0.75, extent * 0.5, 0.1])}"
          pos="{_vec([*centre, 0])}" material="floor" friction="{_vec(FLOOR_FRICTION)}"
          contype="{_FLOOR}" conaffinity="0"/>
    {fence}
    {goal}
    {obstacles}
    {_base_xml("robot", h, base, grip)}
    {_base_xml("human", -h, base, grip)}
    <body name="table" pos="0 0 {TABLE_HEIGHT_M:.6g}">
      <freejoint name="table_free"/>
      <inertial pos="0 0 0" mass="{TABLE_MASS_KG}"
                diaginertia="{_vec(inertia)}"/>
      {table_geoms}
    </body>
  </worldbody>
  <equality>
    <weld name="robot_hold" body1="robot_grip" body2="table" solref="0.005 1"/>
    <weld name="human_hold" body1="human_grip" body2="table" solref="0.005 1"/>
  </equality>
  <actuator>
    {_wheel_actuators(base)}
  </actuator>
</mujoco>"""


def _box_inertia(mass: float, lx: float, ly: float, lz: float) -> tuple[float, float, float]:
    return (
        mass * (ly**2 + lz**2) / 12,
        mass * (lx**2 + lz**2) / 12,
        mass * (lx**2 + ly**2) / 12,
    )


def _wheel_actuators(spec: BaseSpec) -> str:
    w, t = spec.max_wheel_speed, spec.wheel_torque_nm
    return "\n".join(
        f'<velocity name="{name}_wheel_{side}" joint="{name}_wheel_{side}" kv="{spec.wheel_gain}" '
        f'ctrlrange="{-w:.6g} {w:.6g}" forcerange="{-t:.6g} {t:.6g}"/>'
        for name in BASE_NAMES
        for side in ("left", "right")
    )


def wheel_speeds(linear: float, angular: float, spec: BaseSpec = BaseSpec()) -> tuple[float, float]:
    """Differential-drive wheel speeds (left, right; rad/s, positive forward) for a twist
    (``linear`` m/s, ``angular`` rad/s counter-clockwise), both scaled by one factor so that
    neither passes ``spec.max_wheel_speed``: the base keeps the commanded curvature and slows.
    Non-finite commands give zero."""
    if not (math.isfinite(linear) and math.isfinite(angular)):
        return 0.0, 0.0
    half = spec.wheel_separation_m / 2
    left = (linear - angular * half) / spec.wheel_radius_m
    right = (linear + angular * half) / spec.wheel_radius_m
    peak = max(abs(left), abs(right))
    scale = min(1.0, spec.max_wheel_speed / peak) if peak > 0 else 1.0
    return left * scale, right * scale


def _yaw(quat: np.ndarray) -> float:
    """Yaw (rad) of a MuJoCo quaternion [w, x, y, z] about floor z."""
    w, x, y, z = quat
    return math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


class TwinPhysics:
    """The twin (module docstring) of one planner ``scenario`` laid on the floor by ``cal``
    (:meth:`~cocarry.robot.calibration.Calibration.floor_layout`): :meth:`reset` to a table
    pose, command the bases with :meth:`set_twist`, :meth:`advance` the clock, read
    :meth:`table_pose`, :meth:`base_poses` and :meth:`outcome`. Deterministic: the same
    commands at the same times give the same states, bit for bit. Not thread-safe: one thread
    steps it (the twin node holds a lock around it)."""

    def __init__(
        self,
        cal: Calibration,
        scenario: Scenario,
        base: BaseSpec = BaseSpec(),
        grip: GripSpec = GripSpec(),
    ) -> None:
        self.calibration, self.scenario = cal, scenario
        self.layout = cal.floor_layout(scenario)
        self.base_spec, self.grip_spec = base, grip
        self._packed = geometry.as_packed(scenario)
        self.model = mujoco.MjModel.from_xml_string(build_mjcf(cal, self.layout, base, grip))
        self.data = mujoco.MjData(self.model)
        self._scratch = mujoco.MjData(self.model)  # for drawing saved states
        m = self.model

        def jid(name: str) -> int:
            return int(mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, name))

        def gid(name: str) -> int:
            return int(mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, name))

        self._free = {n: int(m.jnt_qposadr[jid(f"{n}_free")]) for n in (*BASE_NAMES, "table")}
        self._free_v = {n: int(m.jnt_dofadr[jid(f"{n}_free")]) for n in (*BASE_NAMES, "table")}
        self._grip = {
            n: [int(m.jnt_qposadr[jid(f"{n}_grip_{a}")]) for a in ("x", "y", "yaw")]
            for n in BASE_NAMES
        }
        self._act = {
            n: [
                int(mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, f"{n}_wheel_{s}"))
                for s in ("left", "right")
            ]
            for n in BASE_NAMES
        }
        self._chassis = {gid(f"{n}_chassis"): n for n in BASE_NAMES}
        self._obstacles = {gid(f"obstacle_{i}") for i in range(len(self.layout.obstacles))}
        self._renderers: dict[tuple[int, int], Any] = {}
        self._render_failed = False
        self._viewer: Any = None
        self.reset()

    # -- state ----------------------------------------------------------------------------

    def reset(self, pose: Any = None) -> None:
        """Put the table at floor pose [x, y, yaw] (m, m, rad; default the scenario's start) at
        rest, each base under its handle facing along the table, the grips at rest, the wheels
        stopped; time 0."""
        start = self.layout.start if pose is None else pose
        x, y, yaw = (float(v) for v in np.asarray(start, dtype=np.float64).reshape(3))
        mujoco.mj_resetData(self.model, self.data)
        d = self.data
        c, s = math.cos(yaw), math.sin(yaw)
        h = self.calibration.handle_offset_m
        for name, offset, z, facing in (
            ("robot", h, 0.0, BASE_FACING_RAD["robot"]),
            ("human", -h, 0.0, BASE_FACING_RAD["human"]),
            ("table", 0.0, TABLE_HEIGHT_M, 0.0),
        ):
            half = (yaw + facing) / 2
            adr = self._free[name]
            d.qpos[adr : adr + 7] = [
                x + offset * c,
                y + offset * s,
                z,
                math.cos(half),
                0,
                0,
                math.sin(half),
            ]
        d.ctrl[:] = 0.0
        mujoco.mj_forward(self.model, d)

    @property
    def time(self) -> float:
        """Simulated time since :meth:`reset` (s)."""
        return float(self.data.time)

    def set_twist(self, base: str, linear: float, angular: float) -> tuple[float, float]:
        """Command ``base`` ("robot" or "human") with a twist (``linear`` m/s forward,
        ``angular`` rad/s counter-clockwise); it holds until the next command. Returns the wheel
        speed targets (left, right; rad/s) after the speed limit (:func:`wheel_speeds`)."""
        if base not in self._act:
            raise ValueError(f"unknown base {base!r}; expected one of {BASE_NAMES}")
        left, right = wheel_speeds(float(linear), float(angular), self.base_spec)
        self.data.ctrl[self._act[base]] = (left, right)
        return left, right

    def step(self, dt: float = TIMESTEP_S) -> None:
        """Advance by ``dt`` s, rounded to whole MuJoCo steps (at least one)."""
        for _ in range(max(1, round(dt / TIMESTEP_S))):
            mujoco.mj_step(self.model, self.data)

    def advance(self, seconds: float) -> None:
        """Advance until :attr:`time` reaches ``time + seconds`` (whole MuJoCo steps; none for
        ``seconds`` under half a step)."""
        target = self.data.time + float(seconds)
        while self.data.time < target - TIMESTEP_S / 2:
            mujoco.mj_step(self.model, self.data)

    def _pose_of(self, name: str) -> np.ndarray:
        q = self.data.qpos[self._free[name] : self._free[name] + 7]
        return np.array([q[0], q[1], _yaw(q[3:7])])

    def table_pose(self) -> np.ndarray:
        """The table's floor pose [x, y, yaw] (m, m, rad in (-pi, pi]), as motion capture sees
        it."""
        return self._pose_of("table")

    def base_poses(self) -> dict[str, np.ndarray]:
        """Each base's floor pose [x, y, yaw] (its centre between the wheels; yaw its heading)."""
        return {name: self._pose_of(name) for name in BASE_NAMES}

    def base_twists(self) -> dict[str, np.ndarray]:
        """Each base's measured twist [linear m/s along its heading, angular rad/s about z]."""
        out = {}
        for name in BASE_NAMES:
            v = self.data.qvel[self._free_v[name] : self._free_v[name] + 6]
            yaw = self._pose_of(name)[2]
            # a free joint's linear velocity is in the world frame, its angular one in the body's
            out[name] = np.array([v[0] * math.cos(yaw) + v[1] * math.sin(yaw), v[5]])
        return out

    def grip_deflections(self) -> dict[str, np.ndarray]:
        """Each compliant joint's deflection from rest: [along the base m, lateral m, yaw rad]."""
        return {n: np.array(self.data.qpos[adr]) for n, adr in self._grip.items()}

    def grip_forces(self) -> dict[str, np.ndarray]:
        """The springs' pull on each base's grip [along N, lateral N, yaw N m] (stiffness times
        deflection; what a force sensor in the wrist would read, without the damping)."""
        g = self.grip_spec
        k = np.array([g.stiffness_npm, g.stiffness_npm, g.yaw_stiffness])
        return {n: -k * q for n, q in self.grip_deflections().items()}

    # -- outcome --------------------------------------------------------------------------

    def touching_obstacles(self) -> list[str]:
        """The bases ("robot", "human") whose chassis touch an obstacle now."""
        hits = set()
        for con in self.data.contact[: self.data.ncon]:
            g1, g2 = int(con.geom1), int(con.geom2)
            for a, b in ((g1, g2), (g2, g1)):
                if a in self._chassis and b in self._obstacles:
                    hits.add(self._chassis[a])
        return sorted(hits)

    def grip_positions(self) -> dict[str, np.ndarray]:
        """Each grip's floor position [x, y] (m): where the table is held, its handle."""
        return {
            n: np.array(self.data.xpos[self.model.body(f"{n}_grip").id][:2]) for n in BASE_NAMES
        }

    def inside_fence(self) -> bool:
        """Whether the table's centre and both handles (the grips) lie inside the fence: the
        points the bridge's safety layer keeps inside, measured. A base's centre may stand up
        to its grip's reach (:class:`GripSpec`) beyond its handle."""
        (x0, y0), (x1, y1) = self.layout.fence
        points = [self.table_pose()[:2], *self.grip_positions().values()]
        return all(x0 <= x <= x1 and y0 <= y <= y1 for x, y in points)

    def table_outcome(self) -> str | None:
        """The simulator's outcome for the table's pose in planner coordinates ("success",
        "obstacle", "wall" or None; :func:`cocarry.sim.geometry.classify`)."""
        pose = self.calibration.pose_to_planner(self.table_pose())
        code = geometry.classify(pose[None, :], self._packed, parallel=False)[0]
        return geometry.OUTCOME_NAMES[int(code)]

    def outcome(self) -> str | None:
        """How the episode stands (module docstring): "success", "obstacle", "wall" or None."""
        result = self.table_outcome()
        if result is not None:
            return result
        if self.touching_obstacles():
            return "obstacle"
        return None if self.inside_fence() else "wall"

    # -- pictures -------------------------------------------------------------------------

    def state(self) -> np.ndarray:
        """A copy of the whole state's positions (MuJoCo ``qpos``), for :meth:`render` later."""
        return np.array(self.data.qpos)

    def render(
        self,
        width: int = 640,
        height: int = 480,
        camera: str = "overview",
        qpos: np.ndarray | None = None,
    ) -> Any:
        """An offscreen frame (H, W, 3 uint8) of the twin now, or of a saved :meth:`state`
        ``qpos`` (drawn on a scratch copy, the twin itself untouched), from ``camera``
        ("overview": oblique over the fence's long side, "top": straight down, "follow": close
        behind the table, :data:`FOLLOW_VIEW`). None when no GL
        context can be made (module docstring); after one failure it does not try again. A
        frame costs 50-100 ms with Mesa's software EGL, so the twin node saves states in real
        time and they are drawn afterwards. A renderer's GL context belongs to the thread that
        made it: render and :meth:`close` from one thread."""
        if self._render_failed:
            return None
        data = self.data
        if qpos is not None:
            data = self._scratch
            data.qpos[:] = qpos
            mujoco.mj_forward(self.model, data)
        key = (int(width), int(height))
        try:
            renderer = self._renderers.get(key)
            if renderer is None:
                renderer = self._renderers[key] = mujoco.Renderer(self.model, key[1], key[0])
            renderer.update_scene(data, camera=self._camera(camera, data))
            return renderer.render().copy()
        except Exception:  # any GL failure (no EGL device, no display): the caller draws in 2-D
            self._render_failed = True
            return None

    def _camera(self, name: str, data: Any) -> Any:
        """A named camera of the model, or for "follow" a free camera looking down at the table
        from behind its human end's left (:data:`FOLLOW_VIEW`)."""
        if name != "follow":
            return name
        distance, azimuth, elevation = FOLLOW_VIEW
        cam = mujoco.MjvCamera()
        cam.type = mujoco.mjtCamera.mjCAMERA_FREE
        cam.lookat[:] = data.xpos[self.model.body("table").id]
        cam.distance, cam.azimuth, cam.elevation = distance, azimuth, elevation
        return cam

    def open_viewer(self) -> bool:
        """Open MuJoCo's interactive viewer on this twin (passive: :meth:`sync_viewer` shows the
        newest state). Needs a display ($DISPLAY or $WAYLAND_DISPLAY); returns whether it
        opened."""
        if not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
            return False
        try:
            import mujoco.viewer  # type: ignore[import-untyped]

            self._viewer = mujoco.viewer.launch_passive(self.model, self.data)
        except Exception:  # no GLFW, no usable display: the caller writes offscreen frames
            self._viewer = None
        return self._viewer is not None

    def sync_viewer(self) -> None:
        """Show the newest state in the viewer, if one is open (a no-op otherwise)."""
        if self._viewer is not None and self._viewer.is_running():
            self._viewer.sync()

    def close(self) -> None:
        """Close the viewer and free the renderers' GL contexts."""
        if self._viewer is not None:
            self._viewer.close()
            self._viewer = None
        for renderer in self._renderers.values():
            renderer.close()
        self._renderers.clear()
