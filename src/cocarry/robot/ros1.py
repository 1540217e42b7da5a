"""ROS 1 for the robot bridge: :class:`Ros1Transport` (the bridge's side) and
:class:`Ros1Floor` (the floor's side: motion capture, joystick, e-stop and the bases, for tests
and a physics twin). The only module that imports ``rospy`` and the ROS message packages.

ROS 1 comes from Debian (``ros-core python3-rospy python3-geometry-msgs python3-sensor-msgs
python3-std-msgs``; ``make system-deps``), whose Python packages live in
:data:`DEBIAN_DIST_PACKAGES`, outside cocarry's virtual environment: :func:`import_ros` adds that
directory to the end of ``sys.path`` (so the environment's own packages still win) when rospy is
not importable otherwise.

One ROS node per process: :func:`ensure_node` starts it on the first use (``anonymous``, so
several cocarry processes may run side by side, and ``disable_signals=True``, so Ctrl+C and
SIGTERM stay cocarry's: the bridge publishes its zero twists before anything shuts down), and
every transport or floor in the process shares it. :meth:`Ros1Transport.close` unregisters its
topics and leaves the node up; rospy shuts it down at exit.

Messages (topics from the calibration file): the table pose as ``geometry_msgs/PoseStamped``
(position x, y in m; yaw from the orientation quaternion; ``header.stamp`` the capture time, or
the arrival time when the stamp is zero), the joystick as ``sensor_msgs/Joy`` (its stamp, or the
arrival time when zero), the e-stop as ``std_msgs/Bool`` and each base's command as
``geometry_msgs/Twist`` (``linear.x`` m/s, ``angular.z`` rad/s, the rest zero). Publishers are
synchronous (``queue_size=None``: ``publish`` writes to every connection before it returns), so
a zero twist published on the way out is on the wire when the process exits. Times are
``rospy.get_time()`` (s).
"""

from __future__ import annotations

import importlib
import importlib.util
import math
import os
import sys
import threading
import time
import warnings
from collections.abc import Sequence
from types import ModuleType
from typing import Any

from cocarry.robot.calibration import Calibration
from cocarry.robot.transport import BASES, JoySample, PoseSample

DEBIAN_DIST_PACKAGES = "/usr/lib/python3/dist-packages"
DEBIAN_PACKAGES = (
    "ros-core python3-rospy python3-geometry-msgs python3-sensor-msgs python3-std-msgs"
)
NODE_NAME = "cocarry"


class RosError(RuntimeError):
    """ROS is not installed, or the master cannot be reached; the message says which and how to
    fix it."""


def add_debian_ros_path() -> None:
    """Make Debian's ROS Python packages importable: append :data:`DEBIAN_DIST_PACKAGES` to
    ``sys.path`` (at the end, so this environment's own packages still win) unless rospy can
    already be found. :class:`RosError` naming the Debian packages when they are not there."""
    if importlib.util.find_spec("rospy") is not None:
        return
    if DEBIAN_DIST_PACKAGES not in sys.path and os.path.isdir(DEBIAN_DIST_PACKAGES):
        sys.path.append(DEBIAN_DIST_PACKAGES)
        importlib.invalidate_caches()
    if importlib.util.find_spec("rospy") is None:
        raise RosError(
            f"ROS 1 is not installed: install the Debian packages {DEBIAN_PACKAGES} "
            "(`make system-deps`)"
        )


def import_ros() -> dict[str, ModuleType]:
    """``rospy``, ``rosgraph`` and the message modules (keys ``rospy``, ``rosgraph``,
    ``geometry_msgs``, ``sensor_msgs``, ``std_msgs``), after :func:`add_debian_ros_path`.
    :class:`RosError` naming the Debian packages when one is missing."""
    add_debian_ros_path()
    try:  # Debian's packages ship no type information
        import geometry_msgs.msg  # type: ignore[import-not-found]
        import rosgraph  # type: ignore[import-not-found]
        import rospy  # type: ignore[import-not-found]
        import sensor_msgs.msg  # type: ignore[import-not-found]
        import std_msgs.msg  # type: ignore[import-not-found]
    except ImportError as exc:
        raise RosError(
            f"ROS 1 is incomplete ({exc}): install the Debian packages {DEBIAN_PACKAGES} "
            "(`make system-deps`)"
        ) from None
    return {
        "rospy": rospy,
        "rosgraph": rosgraph,
        "geometry_msgs": geometry_msgs.msg,
        "sensor_msgs": sensor_msgs.msg,
        "std_msgs": std_msgs.msg,
    }


_node_lock = threading.Lock()


def ensure_node(master_uri: str | None = None, timeout_s: float = 5.0) -> dict[str, ModuleType]:
    """Start this process's ROS node (once; see the module docstring) on the master at
    ``master_uri`` (default ``$ROS_MASTER_URI``) and return :func:`import_ros`'s modules.
    :class:`RosError` when the master does not answer within ``timeout_s`` s, or when the node
    already runs on another master."""
    ros = import_ros()
    rospy, rosgraph = ros["rospy"], ros["rosgraph"]
    with _node_lock:
        if master_uri:
            current = os.environ.get("ROS_MASTER_URI")
            if rospy.core.is_initialized() and current != master_uri:
                raise RosError(
                    f"this process's ROS node already runs on {current}; one master per process"
                )
            os.environ["ROS_MASTER_URI"] = master_uri
        uri = os.environ.get("ROS_MASTER_URI", "http://localhost:11311")
        if rospy.core.is_initialized():
            return ros
        deadline = time.monotonic() + timeout_s
        while not rosgraph.is_master_online(uri):
            if time.monotonic() > deadline:
                raise RosError(
                    f"no ROS master answers at {uri}: start `roscore` or pass --ros-master URI"
                )
            time.sleep(0.1)
        rospy.init_node(NODE_NAME, argv=[], anonymous=True, disable_signals=True)
    return ros


def _yaw(q: Any) -> float:
    """The yaw (rad) of a quaternion's rotation about z (roll and pitch ignored)."""
    return math.atan2(2.0 * (q.w * q.z + q.x * q.y), 1.0 - 2.0 * (q.y * q.y + q.z * q.z))


def _publisher(rospy: ModuleType, topic: str, msg_type: type, *, latch: bool = False) -> Any:
    with warnings.catch_warnings():  # queue_size=None is the synchronous publisher, on purpose
        warnings.simplefilter("ignore", SyntaxWarning)
        return rospy.Publisher(topic, msg_type, queue_size=None, latch=latch)


class Ros1Transport:
    """The bridge's :class:`~cocarry.robot.transport.Transport` over ROS 1: subscribes to the
    calibration's pose, joystick and e-stop topics and publishes each base's Twist on its
    ``cmd_vel`` topic."""

    def __init__(self, calibration: Calibration, master_uri: str | None = None) -> None:
        ros = ensure_node(master_uri)
        self._rospy = rospy = ros["rospy"]
        self._twist = ros["geometry_msgs"].Twist
        self._lock = threading.Lock()
        self._pose: PoseSample | None = None
        self._joy: JoySample | None = None
        self._estop = False
        self._subs = [
            rospy.Subscriber(
                calibration.pose_topic, ros["geometry_msgs"].PoseStamped, self._on_pose
            ),
            rospy.Subscriber(calibration.joy_topic, ros["sensor_msgs"].Joy, self._on_joy),
            rospy.Subscriber(calibration.estop_topic, ros["std_msgs"].Bool, self._on_estop),
        ]
        self._pubs = {
            base: _publisher(rospy, calibration.cmd_vel[base], self._twist) for base in BASES
        }

    def _on_pose(self, msg: Any) -> None:
        now = self.now()
        stamp = msg.header.stamp.to_sec() or now
        p = msg.pose
        sample = PoseSample(p.position.x, p.position.y, _yaw(p.orientation), stamp, now)
        with self._lock:
            self._pose = sample

    def _on_joy(self, msg: Any) -> None:
        stamp = msg.header.stamp.to_sec() or self.now()
        sample = JoySample(tuple(msg.axes), tuple(msg.buttons), stamp)
        with self._lock:
            self._joy = sample

    def _on_estop(self, msg: Any) -> None:
        with self._lock:
            self._estop = bool(msg.data)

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
        msg = self._twist()
        msg.linear.x = float(linear)
        msg.angular.z = float(angular)
        self._pubs[base].publish(msg)

    def now(self) -> float:
        return float(self._rospy.get_time())

    def subscribers(self, base: str) -> int:
        """How many subscribers ``base``'s command topic has now."""
        return int(self._pubs[base].get_num_connections())

    def close(self) -> None:
        for sub in self._subs:
            sub.unregister()
        for pub in self._pubs.values():
            pub.unregister()
        self._subs, self._pubs = [], {}


class Ros1Floor:
    """The floor's side of the bridge's topics (motion capture, joystick, e-stop and the two
    bases), for tests and a physics twin: publish with :meth:`publish_pose`,
    :meth:`publish_joy` and :meth:`publish_estop` (latched), read the commands the bases got
    from :attr:`twists`, ``base -> [(arrival time, linear, angular), ...]``."""

    def __init__(self, calibration: Calibration, master_uri: str | None = None) -> None:
        ros = ensure_node(master_uri)
        self._rospy = rospy = ros["rospy"]
        self._msgs = ros
        self._lock = threading.Lock()
        self.twists: dict[str, list[tuple[float, float, float]]] = {base: [] for base in BASES}
        gm, sm, std = ros["geometry_msgs"], ros["sensor_msgs"], ros["std_msgs"]
        self._pose_pub = _publisher(rospy, calibration.pose_topic, gm.PoseStamped)
        self._joy_pub = _publisher(rospy, calibration.joy_topic, sm.Joy)
        self._estop_pub = _publisher(rospy, calibration.estop_topic, std.Bool, latch=True)
        self._subs = [
            rospy.Subscriber(
                calibration.cmd_vel[base], gm.Twist, self._on_twist, callback_args=base
            )
            for base in BASES
        ]

    def _on_twist(self, msg: Any, base: str) -> None:
        with self._lock:
            self.twists[base].append((self.now(), msg.linear.x, msg.angular.z))

    def now(self) -> float:
        return float(self._rospy.get_time())

    def publish_pose(self, x: float, y: float, yaw: float, stamp: float | None = None) -> None:
        """The table's floor pose (m, m, rad), captured at ``stamp`` (default now)."""
        msg = self._msgs["geometry_msgs"].PoseStamped()
        msg.header.stamp = self._rospy.Time.from_sec(self.now() if stamp is None else stamp)
        msg.header.frame_id = "floor"
        msg.pose.position.x, msg.pose.position.y = float(x), float(y)
        msg.pose.orientation.z = math.sin(yaw / 2.0)
        msg.pose.orientation.w = math.cos(yaw / 2.0)
        self._pose_pub.publish(msg)

    def publish_joy(self, axes: Sequence[float], buttons: Sequence[int]) -> None:
        """A joystick message, stamped now."""
        msg = self._msgs["sensor_msgs"].Joy()
        msg.header.stamp = self._rospy.Time.from_sec(self.now())
        msg.axes = [float(a) for a in axes]
        msg.buttons = [int(b) for b in buttons]
        self._joy_pub.publish(msg)

    def publish_estop(self, stop: bool) -> None:
        """The e-stop's state (True = stop), latched for late subscribers."""
        self._estop_pub.publish(self._msgs["std_msgs"].Bool(data=bool(stop)))

    def connected(self) -> bool:
        """Whether the bridge's node has subscribed to the pose and joystick topics and
        advertised both bases' commands (so nothing published now is lost)."""
        return (
            self._pose_pub.get_num_connections() > 0
            and self._joy_pub.get_num_connections() > 0
            and all(sub.get_num_connections() > 0 for sub in self._subs)
        )

    def last_twist(self, base: str) -> tuple[float, float] | None:
        """The last (linear, angular) ``base`` received, or None."""
        with self._lock:
            got = self.twists[base]
            return (got[-1][1], got[-1][2]) if got else None

    def close(self) -> None:
        for sub in self._subs:
            sub.unregister()
        for pub in (self._pose_pub, self._joy_pub, self._estop_pub):
            pub.unregister()
        self._subs = []
