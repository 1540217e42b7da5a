"""What the robot bridge talks to: the :class:`Transport` protocol, the default topic names and
an in-memory :class:`LoopbackTransport` for tests.

The bridge (:mod:`cocarry.robot.bridge`) never touches a middleware itself. It reads the latest
table pose, the latest joystick message and the e-stop state, and publishes one twist per base,
all through a :class:`Transport`:

- :meth:`Transport.latest_pose` -- the table's latest floor pose (x m, y m, yaw rad; floor frame,
  yaw counter-clockwise from floor +x) with its capture stamp and the local time it arrived;
- :meth:`Transport.latest_joy` -- the latest joystick axes and buttons with their stamp;
- :meth:`Transport.estop` -- whether the latest e-stop message said stop;
- :meth:`Transport.publish` -- one base's command: ``linear`` (m/s, forward along the base's
  heading) and ``angular`` (rad/s, counter-clockwise seen from above);
- :meth:`Transport.now` -- the transport's clock (s), the one every stamp is on;
- :meth:`Transport.close` -- release everything (it does not publish; the bridge publishes its
  zero twists before closing).

Messages and default topics (the calibration file's ``topics`` and ``bases`` may rename them):
table pose ``geometry_msgs/PoseStamped`` on :data:`POSE_TOPIC`, joystick ``sensor_msgs/Joy`` on
:data:`JOY_TOPIC`, e-stop ``std_msgs/Bool`` on :data:`ESTOP_TOPIC`, and one
``geometry_msgs/Twist`` per base on :data:`ROBOT_CMD_VEL` and :data:`HUMAN_CMD_VEL`
(``linear.x``, ``angular.z``).

ROS 1 is :class:`cocarry.robot.ros1.Ros1Transport`. A ROS 2 transport would be one more class
implementing this protocol (say ``cocarry.robot.ros2.Ros2Transport``): an ``rclpy`` node with
the same three subscriptions and two publishers (the message types are the same names in ROS
2), its callbacks run by an executor spinning on a background thread, ``now()`` from the node's
clock, and ``close()`` destroying the node. Nothing else in the bridge would change.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

POSE_TOPIC = "/mocap/table/pose"
JOY_TOPIC = "/joy"
ESTOP_TOPIC = "/estop"
ROBOT_CMD_VEL = "/robot/cmd_vel"
HUMAN_CMD_VEL = "/human/cmd_vel"

BASES = ("robot", "human")  # the two ends, in the order the bridge publishes them


@dataclass(frozen=True)
class PoseSample:
    """A table pose on the floor: ``x``, ``y`` (m) and ``yaw`` (rad), floor frame; ``stamp`` the
    capture time (s, the transport's clock) and ``received`` when it arrived (same clock)."""

    x: float
    y: float
    yaw: float
    stamp: float
    received: float


@dataclass(frozen=True)
class JoySample:
    """A joystick message: ``axes`` (each in [-1, 1]), ``buttons`` (0 or 1) and ``stamp``, the
    time it was sent (s, the transport's clock; its arrival time where the sender gave none)."""

    axes: tuple[float, ...]
    buttons: tuple[int, ...]
    stamp: float


@runtime_checkable
class Transport(Protocol):
    """The bridge's view of the robots (see the module docstring)."""

    def latest_pose(self) -> PoseSample | None:
        """The newest table pose, or None before the first one."""
        ...

    def latest_joy(self) -> JoySample | None:
        """The newest joystick message, or None before the first one."""
        ...

    def estop(self) -> bool:
        """True when the newest e-stop message said stop (False before any message)."""
        ...

    def publish(self, base: str, linear: float, angular: float) -> None:
        """Send ``base`` (one of :data:`BASES`) its twist: ``linear`` m/s, ``angular`` rad/s."""
        ...

    def now(self) -> float:
        """The transport's clock (s)."""
        ...

    def close(self) -> None:
        """Release subscriptions, publishers and connections."""
        ...


class LoopbackTransport:
    """An in-memory :class:`Transport`: tests (and dry runs) feed poses, joystick messages and
    e-stop states with the ``put_*`` methods and read what was published from :attr:`sent`, a
    list of ``(time, base, linear, angular)``. Thread-safe. ``clock`` is its time source
    (default ``time.monotonic``); tests pass a fake clock for deterministic watchdogs."""

    def __init__(self, clock: Callable[[], float] = time.monotonic) -> None:
        self._clock = clock
        self._lock = threading.Lock()
        self._pose: PoseSample | None = None
        self._joy: JoySample | None = None
        self._estop = False
        self.sent: list[tuple[float, str, float, float]] = []
        self.closed = False

    def put_pose(self, x: float, y: float, yaw: float, stamp: float | None = None) -> None:
        """A new table pose (floor frame: m, m, rad), captured at ``stamp`` (default now)."""
        now = self.now()
        with self._lock:
            self._pose = PoseSample(x, y, yaw, now if stamp is None else stamp, now)

    def put_joy(
        self, axes: Sequence[float], buttons: Sequence[int], stamp: float | None = None
    ) -> None:
        """A new joystick message, sent at ``stamp`` (default now)."""
        with self._lock:
            self._joy = JoySample(
                tuple(float(a) for a in axes),
                tuple(int(b) for b in buttons),
                self.now() if stamp is None else stamp,
            )

    def put_estop(self, stop: bool) -> None:
        """A new e-stop message (True = stop)."""
        with self._lock:
            self._estop = bool(stop)

    def latest_pose(self) -> PoseSample | None:
        with self._lock:
            return self._pose

    def latest_joy(self) -> JoySample | None:
        with self._lock:
            return self._joy

    def estop(self) -> bool:
        with self._lock:
            return self._estop

    def publish(self, base: str, linear: float, angular: float) -> None:
        if base not in BASES:
            raise ValueError(f"unknown base {base!r}; expected one of {BASES}")
        with self._lock:
            self.sent.append((self.now(), base, float(linear), float(angular)))

    def now(self) -> float:
        return float(self._clock())

    def close(self) -> None:
        self.closed = True

    def last_sent(self, base: str) -> tuple[float, float] | None:
        """The last ``(linear, angular)`` published to ``base``, or None."""
        with self._lock:
            for _, b, lin, ang in reversed(self.sent):
                if b == base:
                    return lin, ang
        return None
