"""The calibration file: how the planner's pixel world sits on the floor, and the robots' limits.

Frames and units:

- **Floor**: the motion-capture frame, seen from above. x, y in metres, right-handed (z up), a
  yaw in rad counter-clockwise from floor +x. The table's floor pose is its centre and the yaw
  of its robot end (the end the planner drives).
- **Planner**: cocarry's world, x, y in pixels with y pointing *down* the screen, theta in
  [0, 2 pi) (:func:`cocarry.sim.angles.wrap_to_2pi`); the table's robot end points along
  ``(cos theta, -sin theta)`` (:func:`cocarry.sim.footprint.to_world`), so theta turns the
  table counter-clockwise on screen.

The file (YAML; see ``calibration_default.yaml``, the packaged default, and
:func:`load_calibration`) names the floor point of the planner's pixel (0, 0) (``origin_m``),
the scale (``pixels_per_metre``), the floor axis each planner axis points along (``axes``, each
one of ``+x -x +y -y``, one per floor axis, so planner rectangles stay rectangles on the floor),
and a heading offset (planner theta = the floor yaw mapped through the axes + the offset).
With ``axes = {x: +x, y: -y}`` (the default) the planner picture is the floor seen from above
and planner theta equals floor yaw.

Required fields: ``pixels_per_metre``, ``origin_m``, ``axes``, ``table``, ``limits``,
``admittance``, ``watchdog_s``, ``fence_m``. Optional: ``heading_offset_rad`` (0), ``bases``
and ``topics`` (the defaults of :mod:`cocarry.robot.transport`), ``joy`` (stick axes 0 and 1,
dead-man button 4, a shoulder button on common pads, and ``invert_y`` true: ROS joystick drivers
read +1 for a stick pushed away from the user, which is up the screen, planner -y), ``goal_m`` and
``obstacles_m`` (else the map's). Unknown fields are errors (a typo in a safety limit must not
pass silently). Every error is a :class:`CalibrationError` naming the file and the field.
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from importlib import resources
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from cocarry.io.userfiles import load_yaml_file
from cocarry.robot.transport import (
    ESTOP_TOPIC,
    HUMAN_CMD_VEL,
    JOY_TOPIC,
    POSE_TOPIC,
    ROBOT_CMD_VEL,
)
from cocarry.sim.angles import wrap_to_2pi, wrap_to_pi
from cocarry.sim.scenario import WINDOW, Scenario

DEFAULT_CALIBRATION = "calibration_default.yaml"  # in this package
_AXIS_NAMES = {"+x": (1.0, 0.0), "-x": (-1.0, 0.0), "+y": (0.0, 1.0), "-y": (0.0, -1.0)}
_REQUIRED = (
    "pixels_per_metre",
    "origin_m",
    "axes",
    "table",
    "limits",
    "admittance",
    "watchdog_s",
    "fence_m",
)
_OPTIONAL = ("heading_offset_rad", "bases", "topics", "joy", "goal_m", "obstacles_m")


class CalibrationError(ValueError):
    """A calibration file that cannot be used; the message names the file and the field."""


@dataclass(frozen=True)
class JoyMapping:
    """Which ``sensor_msgs/Joy`` entries drive the human end: the stick's ``axis_x`` and
    ``axis_y`` indices, the ``deadman_button`` index (held = 1 = the human end may move), and
    ``invert_y`` (negate the y axis before it becomes a planner force: most ROS joystick
    drivers read +1 for a stick pushed forward, and "forward" is planner -y on a screen)."""

    axis_x: int = 0
    axis_y: int = 1
    deadman_button: int = 4
    invert_y: bool = True

    def force(self, axes: Sequence[float]) -> np.ndarray:
        """The planner force (2,) in [-1, 1]^2 a joystick's ``axes`` ask for (a missing axis
        reads 0, a non-finite one 0)."""
        raw = [
            float(axes[i]) if i < len(axes) and math.isfinite(axes[i]) else 0.0
            for i in (self.axis_x, self.axis_y)
        ]
        if self.invert_y:
            raw[1] = -raw[1]
        return np.clip(np.array(raw), -1.0, 1.0)

    def axes_for(self, force: ArrayLike) -> list[float]:
        """The joystick axes that :meth:`force` reads as ``force`` (2,): the inverse, for a
        program standing in for the person (a twin's simulated teleoperator). Axes it does not
        use are 0."""
        f = np.clip(np.asarray(force, dtype=np.float64).reshape(2), -1.0, 1.0)
        axes = [0.0] * (max(self.axis_x, self.axis_y) + 1)
        axes[self.axis_x] = float(f[0])
        axes[self.axis_y] = float(-f[1] if self.invert_y else f[1])
        return axes


@dataclass(frozen=True)
class Limits:
    """Per-base command limits: ``linear_mps`` |forward speed| (m/s), ``angular_rps`` |turn
    rate| (rad/s), and the largest change per second of each (m/s^2, rad/s^2)."""

    linear_mps: float
    angular_rps: float
    linear_accel_mps2: float
    angular_accel_rps2: float


@dataclass(frozen=True)
class AdmittanceGains:
    """The admittance law's steady-state gains (:mod:`cocarry.robot.admittance`): both ends
    pushing fully the same way settle the table centre at ``mps_per_unit_force`` m/s; one end
    pushing fully across the table, the other not at all (a unit torque), settles its turn at
    ``rad_per_s_per_unit_torque`` rad/s."""

    mps_per_unit_force: float
    rad_per_s_per_unit_torque: float


@dataclass(frozen=True)
class FloorLayout:
    """A scenario on the floor (metres, floor frame): ``start`` the table's initial pose
    [x, y, yaw], ``goal`` [x, y], ``obstacles`` (K, 2) centres with ``obstacle_sizes`` (K, 2)
    extents along floor x and y, and ``fence`` [[xmin, ymin], [xmax, ymax]], the workspace the
    safety layer keeps every base and the table centre inside. What a physics twin builds its
    world from."""

    start: np.ndarray
    goal: np.ndarray
    obstacles: np.ndarray
    obstacle_sizes: np.ndarray
    fence: np.ndarray


@dataclass(frozen=True)
class Calibration:
    """A validated calibration file (see the module docstring for frames and fields).

    ``source`` names the file in messages. Conversions take floats or arrays whose last axis
    holds the pose (3) or vector (2) and return float64 arrays of the same shape.
    """

    pixels_per_metre: float
    origin_m: tuple[float, float]
    axes: tuple[str, str]
    handle_offset_m: float
    limits: Limits
    admittance: AdmittanceGains
    watchdog_s: float
    fence_m: tuple[tuple[float, float], tuple[float, float]]
    heading_offset_rad: float = 0.0
    cmd_vel: Mapping[str, str] = field(
        default_factory=lambda: {"robot": ROBOT_CMD_VEL, "human": HUMAN_CMD_VEL}
    )
    pose_topic: str = POSE_TOPIC
    joy_topic: str = JOY_TOPIC
    estop_topic: str = ESTOP_TOPIC
    joy: JoyMapping = field(default_factory=JoyMapping)
    goal_m: tuple[float, float] | None = None
    obstacles_m: tuple[tuple[tuple[float, float], tuple[float, float]], ...] | None = None
    source: str = "calibration"

    # -- the axes ---------------------------------------------------------------------------

    @property
    def floor_axes(self) -> np.ndarray:
        """The 2x2 matrix whose columns are the floor directions of planner +x and +y (a signed
        permutation, so orthonormal: its transpose is its inverse)."""
        return np.array([_AXIS_NAMES[self.axes[0]], _AXIS_NAMES[self.axes[1]]]).T

    @property
    def yaw_sign(self) -> float:
        """+1 when planner theta grows as floor yaw grows, -1 when the axes mirror the turn
        (planner y down makes an unmirrored picture a determinant of -1)."""
        return -float(np.linalg.det(self.floor_axes))

    # -- vectors and rates ------------------------------------------------------------------

    def vector_to_planner(self, v_m: ArrayLike) -> np.ndarray:
        """A floor vector (..., 2) in m (or m/s) -> the planner vector in px (or px/s)."""
        return np.asarray(v_m, dtype=np.float64) @ self.floor_axes * self.pixels_per_metre

    def vector_to_floor(self, v_px: ArrayLike) -> np.ndarray:
        """A planner vector (..., 2) in px (or px/s) -> the floor vector in m (or m/s)."""
        return np.asarray(v_px, dtype=np.float64) @ self.floor_axes.T / self.pixels_per_metre

    def direction_to_floor(self, u: ArrayLike) -> np.ndarray:
        """A unitless planner vector (..., 2), such as a force in [-1, 1]^2, turned onto the
        floor axes (no scaling)."""
        return np.asarray(u, dtype=np.float64) @ self.floor_axes.T

    def yaw_rate_to_planner(self, rate: ArrayLike) -> np.ndarray:
        """A floor yaw rate (rad/s) -> the planner's theta rate (rad/s)."""
        return self.yaw_sign * np.asarray(rate, dtype=np.float64)

    # -- poses ------------------------------------------------------------------------------

    def pose_to_planner(self, pose_m: ArrayLike) -> np.ndarray:
        """A floor pose (..., 3) [x m, y m, yaw rad] -> the planner pose [x px, y px, theta rad]
        with theta in [0, 2 pi)."""
        pose = np.asarray(pose_m, dtype=np.float64)
        xy = self.vector_to_planner(pose[..., :2] - np.asarray(self.origin_m))
        heading = np.stack([np.cos(pose[..., 2]), np.sin(pose[..., 2])], axis=-1) @ self.floor_axes
        theta = wrap_to_2pi(np.arctan2(-heading[..., 1], heading[..., 0]) + self.heading_offset_rad)
        return np.concatenate([xy, np.asarray(theta)[..., None]], axis=-1)

    def pose_to_floor(self, pose_px: ArrayLike) -> np.ndarray:
        """A planner pose (..., 3) [x px, y px, theta rad] -> the floor pose [x m, y m, yaw rad]
        with yaw in (-pi, pi]. The inverse of :meth:`pose_to_planner`."""
        pose = np.asarray(pose_px, dtype=np.float64)
        xy = np.asarray(self.origin_m) + self.vector_to_floor(pose[..., :2])
        th = pose[..., 2] - self.heading_offset_rad
        heading = np.stack([np.cos(th), -np.sin(th)], axis=-1) @ self.floor_axes.T
        yaw = wrap_to_pi(np.arctan2(heading[..., 1], heading[..., 0]))
        return np.concatenate([xy, np.asarray(yaw)[..., None]], axis=-1)

    # -- scenarios --------------------------------------------------------------------------

    def scenario(
        self, map_scenario: Scenario | None, start_px: ArrayLike | None = None
    ) -> Scenario:
        """The scenario the planner plans in: the floor's goal and obstacles (``goal_m``,
        ``obstacles_m``) in planner px where the file gives them, else ``map_scenario``'s.
        ``start_px`` (a planner pose, usually the first measured one) replaces the map's start;
        without a map the window is the default :data:`cocarry.sim.scenario.WINDOW` and the
        start defaults to its centre, theta 0. Raises CalibrationError when there is no goal."""
        if map_scenario is None and self.goal_m is None:
            raise CalibrationError(
                f"{self.source}: field 'goal_m' is needed when no map is given (--map)"
            )
        base = map_scenario
        if base is None:
            w, h = WINDOW
            base = Scenario(
                table_init=np.array([w / 2, h / 2, 0.0]),
                goal=np.zeros(2),  # replaced by goal_m below
                obstacles=np.zeros((0, 2)),
                obstacle_sizes=np.zeros((0, 2)),
                name="floor",
            )
        goal = (
            base.goal
            if self.goal_m is None
            else self.vector_to_planner(np.subtract(self.goal_m, self.origin_m))
        )
        obstacles, sizes = base.obstacles, base.obstacle_sizes
        if self.obstacles_m is not None:
            centres = np.array([c for c, _ in self.obstacles_m], dtype=np.float64).reshape(-1, 2)
            extents = np.array([s for _, s in self.obstacles_m], dtype=np.float64).reshape(-1, 2)
            obstacles = self.vector_to_planner(centres - np.asarray(self.origin_m))
            sizes = np.abs(self.vector_to_planner(extents))
        start = base.table_init if start_px is None else np.asarray(start_px, dtype=np.float64)
        return replace(base, table_init=start, goal=goal, obstacles=obstacles, obstacle_sizes=sizes)

    def floor_layout(self, scenario: Scenario) -> FloorLayout:
        """``scenario`` (planner px) on the floor: see :class:`FloorLayout`."""
        return FloorLayout(
            start=self.pose_to_floor(scenario.table_init),
            goal=np.asarray(self.origin_m) + self.vector_to_floor(scenario.goal),
            obstacles=(
                np.asarray(self.origin_m) + self.vector_to_floor(scenario.obstacles)
            ).reshape(-1, 2),
            obstacle_sizes=np.abs(self.vector_to_floor(scenario.obstacle_sizes)).reshape(-1, 2),
            fence=np.array(self.fence_m, dtype=np.float64),
        )

    # -- the table on the floor -------------------------------------------------------------

    def handles_m(self, pose_m: ArrayLike) -> np.ndarray:
        """The floor positions (..., 2, 2) of the robot handle (index 0) and the human handle
        (index 1) for floor poses (..., 3): ``handle_offset_m`` ahead of and behind the centre
        along the yaw."""
        pose = np.asarray(pose_m, dtype=np.float64)
        axis = np.stack([np.cos(pose[..., 2]), np.sin(pose[..., 2])], axis=-1)
        centre = pose[..., :2]
        off = self.handle_offset_m * axis
        return np.stack([centre + off, centre - off], axis=-2)

    def to_dict(self) -> dict[str, Any]:
        """The calibration as the plain YAML-shaped dict it was read from (episode meta)."""
        out: dict[str, Any] = {
            "pixels_per_metre": self.pixels_per_metre,
            "origin_m": list(self.origin_m),
            "axes": {"x": self.axes[0], "y": self.axes[1]},
            "heading_offset_rad": self.heading_offset_rad,
            "table": {"handle_offset_m": self.handle_offset_m},
            "bases": {name: {"cmd_vel": topic} for name, topic in self.cmd_vel.items()},
            "topics": {"pose": self.pose_topic, "joy": self.joy_topic, "estop": self.estop_topic},
            "joy": {
                "axis_x": self.joy.axis_x,
                "axis_y": self.joy.axis_y,
                "deadman_button": self.joy.deadman_button,
                "invert_y": self.joy.invert_y,
            },
            "limits": {
                "linear_mps": self.limits.linear_mps,
                "angular_rps": self.limits.angular_rps,
                "linear_accel_mps2": self.limits.linear_accel_mps2,
                "angular_accel_rps2": self.limits.angular_accel_rps2,
            },
            "admittance": {
                "mps_per_unit_force": self.admittance.mps_per_unit_force,
                "rad_per_s_per_unit_torque": self.admittance.rad_per_s_per_unit_torque,
            },
            "watchdog_s": self.watchdog_s,
            "fence_m": [list(self.fence_m[0]), list(self.fence_m[1])],
        }
        if self.goal_m is not None:
            out["goal_m"] = list(self.goal_m)
        if self.obstacles_m is not None:
            out["obstacles_m"] = [{"centre": list(c), "size": list(s)} for c, s in self.obstacles_m]
        return out

    def describe(self) -> str:
        """A few lines for people: where the planner window's corners land on the floor, the
        heading convention, the fence and the limits."""
        w, h = WINDOW
        corners = self.vector_to_floor(np.array([[0, 0], [w, 0], [w, h], [0, h]])) + np.asarray(
            self.origin_m
        )
        east = self.pose_to_planner([0.0, 0.0, 0.0])[2]
        lines = [
            f"calibration {self.source}",
            f"  scale: {self.pixels_per_metre:g} px per m; planner +x -> floor {self.axes[0]}, "
            f"planner +y -> floor {self.axes[1]}",
            "  planner window (0,0) (w,0) (w,h) (0,h) on the floor (m): "
            + " ".join(f"({x:.3f}, {y:.3f})" for x, y in corners),
            f"  floor yaw 0 -> planner theta {east:.4f} rad; yaw sign {self.yaw_sign:+.0f}",
            f"  handles {self.handle_offset_m:g} m from the table centre",
            f"  fence (m): x {self.fence_m[0][0]:g}..{self.fence_m[1][0]:g}, "
            f"y {self.fence_m[0][1]:g}..{self.fence_m[1][1]:g}",
            f"  limits: {self.limits.linear_mps:g} m/s, {self.limits.angular_rps:g} rad/s, "
            f"{self.limits.linear_accel_mps2:g} m/s^2, {self.limits.angular_accel_rps2:g} rad/s^2;"
            f" watchdog {self.watchdog_s:g} s",
            f"  topics: pose {self.pose_topic}, joy {self.joy_topic}, estop {self.estop_topic}, "
            + ", ".join(f"{b} {t}" for b, t in self.cmd_vel.items()),
        ]
        if self.goal_m is not None:
            lines.append(f"  goal (m): {list(self.goal_m)}")
        if self.obstacles_m is not None:
            lines.append(f"  obstacles (m): {len(self.obstacles_m)}")
        return "\n".join(lines)


# -- reading the file -----------------------------------------------------------------------


class _Reader:
    """Field-by-field checks that name the file and the dotted field in every error."""

    def __init__(self, source: str) -> None:
        self.source = source

    def fail(self, name: str, problem: str) -> CalibrationError:
        return CalibrationError(f"{self.source}: field {name!r} {problem}")

    def mapping(self, value: Any, name: str, keys: tuple[str, ...], required: tuple[str, ...]):
        if not isinstance(value, Mapping):
            raise self.fail(name, f"must be a mapping with {list(keys)}, got {value!r}")
        unknown = [k for k in value if k not in keys]
        if unknown:
            raise self.fail(name, f"has unknown key(s) {unknown}; expected {list(keys)}")
        missing = [k for k in required if k not in value]
        if missing:
            sep = "." if name else ""
            raise self.fail(f"{name}{sep}{missing[0]}", "is missing")
        return value

    def number(self, value: Any, name: str, *, positive: bool = False) -> float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise self.fail(name, f"must be a number, got {value!r}")
        x = float(value)
        if not math.isfinite(x):
            raise self.fail(name, f"must be finite, got {value!r}")
        if positive and x <= 0:
            raise self.fail(name, f"must be > 0, got {value!r}")
        return x

    def index(self, value: Any, name: str) -> int:
        if isinstance(value, bool) or not isinstance(value, int) or value < 0:
            raise self.fail(name, f"must be an index >= 0, got {value!r}")
        return int(value)

    def flag(self, value: Any, name: str) -> bool:
        if not isinstance(value, bool):
            raise self.fail(name, f"must be true or false, got {value!r}")
        return value

    def point(self, value: Any, name: str, *, positive: bool = False) -> tuple[float, float]:
        if not isinstance(value, list | tuple) or len(value) != 2:
            raise self.fail(name, f"must be a pair [x, y], got {value!r}")
        return (
            self.number(value[0], f"{name}[0]", positive=positive),
            self.number(value[1], f"{name}[1]", positive=positive),
        )

    def topic(self, value: Any, name: str) -> str:
        if (
            not isinstance(value, str)
            or not value.startswith("/")
            or any(c.isspace() for c in value)
        ):
            raise self.fail(name, f"must be a topic name such as '/joy', got {value!r}")
        return value


def parse_calibration(data: Any, source: str = "calibration") -> Calibration:
    """A :class:`Calibration` from the parsed YAML ``data`` (see the module docstring);
    :class:`CalibrationError` naming ``source`` and the field on anything unusable."""
    r = _Reader(source)
    top = r.mapping(data, "", _REQUIRED + _OPTIONAL, _REQUIRED)

    axes_raw = r.mapping(top["axes"], "axes", ("x", "y"), ("x", "y"))
    axes = []
    for key in ("x", "y"):
        name = axes_raw[key]
        if name not in _AXIS_NAMES:
            raise r.fail(f"axes.{key}", f"must be one of {list(_AXIS_NAMES)}, got {name!r}")
        axes.append(name)
    if axes[0][1] == axes[1][1]:
        raise r.fail("axes", f"must use floor x once and floor y once, got {axes_raw!r}")

    table = r.mapping(top["table"], "table", ("handle_offset_m",), ("handle_offset_m",))
    lim_keys = ("linear_mps", "angular_rps", "linear_accel_mps2", "angular_accel_rps2")
    lim = r.mapping(top["limits"], "limits", lim_keys, lim_keys)
    adm_keys = ("mps_per_unit_force", "rad_per_s_per_unit_torque")
    adm = r.mapping(top["admittance"], "admittance", adm_keys, adm_keys)

    fence_raw = top["fence_m"]
    if not isinstance(fence_raw, list | tuple) or len(fence_raw) != 2:
        raise r.fail("fence_m", f"must be [[xmin, ymin], [xmax, ymax]], got {fence_raw!r}")
    lo, hi = r.point(fence_raw[0], "fence_m[0]"), r.point(fence_raw[1], "fence_m[1]")
    if not (lo[0] < hi[0] and lo[1] < hi[1]):
        raise r.fail("fence_m", f"must have xmin < xmax and ymin < ymax, got {fence_raw!r}")

    bases_raw = r.mapping(top.get("bases", {}), "bases", ("robot", "human"), ())
    cmd_vel = {"robot": ROBOT_CMD_VEL, "human": HUMAN_CMD_VEL}
    for base, spec in bases_raw.items():
        spec = r.mapping(spec, f"bases.{base}", ("cmd_vel",), ("cmd_vel",))
        cmd_vel[base] = r.topic(spec["cmd_vel"], f"bases.{base}.cmd_vel")
    topics_raw = r.mapping(top.get("topics", {}), "topics", ("pose", "joy", "estop"), ())
    topics = {"pose": POSE_TOPIC, "joy": JOY_TOPIC, "estop": ESTOP_TOPIC}
    for key, value in topics_raw.items():
        topics[key] = r.topic(value, f"topics.{key}")
    used = [*topics.values(), *cmd_vel.values()]
    if len(set(used)) != len(used):
        raise r.fail("topics", f"every topic must be different, got {used}")

    joy_keys = ("axis_x", "axis_y", "deadman_button", "invert_y")
    joy_raw = r.mapping(top.get("joy", {}), "joy", joy_keys, ())
    default_joy = JoyMapping()
    joy = JoyMapping(
        axis_x=r.index(joy_raw.get("axis_x", default_joy.axis_x), "joy.axis_x"),
        axis_y=r.index(joy_raw.get("axis_y", default_joy.axis_y), "joy.axis_y"),
        deadman_button=r.index(
            joy_raw.get("deadman_button", default_joy.deadman_button), "joy.deadman_button"
        ),
        invert_y=r.flag(joy_raw.get("invert_y", default_joy.invert_y), "joy.invert_y"),
    )
    if joy.axis_x == joy.axis_y:
        raise r.fail("joy", f"axis_x and axis_y must differ, got {joy.axis_x}")

    goal = None if top.get("goal_m") is None else r.point(top["goal_m"], "goal_m")
    obstacles = None
    if "obstacles_m" in top:
        raw = top["obstacles_m"] if top["obstacles_m"] is not None else []
        if not isinstance(raw, list):
            raise r.fail("obstacles_m", f"must be a list of {{centre, size}}, got {raw!r}")
        rows = []
        for i, item in enumerate(raw):
            where = f"obstacles_m[{i}]"
            item = r.mapping(item, where, ("centre", "size"), ("centre", "size"))
            rows.append(
                (
                    r.point(item["centre"], f"{where}.centre"),
                    r.point(item["size"], f"{where}.size", positive=True),
                )
            )
        obstacles = tuple(rows)

    return Calibration(
        pixels_per_metre=r.number(top["pixels_per_metre"], "pixels_per_metre", positive=True),
        origin_m=r.point(top["origin_m"], "origin_m"),
        axes=(axes[0], axes[1]),
        handle_offset_m=r.number(table["handle_offset_m"], "table.handle_offset_m", positive=True),
        limits=Limits(*(r.number(lim[k], f"limits.{k}", positive=True) for k in lim_keys)),
        admittance=AdmittanceGains(
            *(r.number(adm[k], f"admittance.{k}", positive=True) for k in adm_keys)
        ),
        watchdog_s=r.number(top["watchdog_s"], "watchdog_s", positive=True),
        fence_m=(lo, hi),
        heading_offset_rad=r.number(top.get("heading_offset_rad", 0.0), "heading_offset_rad"),
        cmd_vel=cmd_vel,
        pose_topic=topics["pose"],
        joy_topic=topics["joy"],
        estop_topic=topics["estop"],
        joy=joy,
        goal_m=goal,
        obstacles_m=obstacles,
        source=source,
    )


def load_calibration(path: str | os.PathLike[str] | None = None) -> Calibration:
    """Read and check the calibration file at ``path`` (default: the packaged
    ``calibration_default.yaml``, the simulator's 1200 x 600 px world as a 6 x 3 m floor at
    200 px/m). Raises :class:`CalibrationError` naming the file and the field."""
    if path is None:
        with resources.as_file(resources.files(__package__) / DEFAULT_CALIBRATION) as p:
            return parse_calibration(
                load_yaml_file(p, "calibration file", CalibrationError), str(p)
            )
    data = load_yaml_file(path, "calibration file", CalibrationError)
    return parse_calibration(data, str(path))
