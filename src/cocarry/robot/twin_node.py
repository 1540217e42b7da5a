"""The physics twin as a ROS 1 participant: it stands where the floor stands.

:class:`TwinNode` steps a :class:`~cocarry.robot.twin_physics.TwinPhysics` in real time on a
thread of its own and speaks the floor's side of the bridge's topics through
:class:`cocarry.robot.ros1.Ros1Floor` (the calibration's topic names):

- **motion capture**: the table's floor pose as ``geometry_msgs/PoseStamped`` at ``rate_hz``
  (120 by default, a common motion-capture rate), each stamped with its capture time (the
  physics time it was taken at, on the ROS clock) and published ``latency_s`` later (0 by
  default; a real system's tens of ms go here; rounded up to the next capture), with Gaussian
  noise of ``noise_m`` (x and y) and ``noise_rad`` (yaw) drawn from ``seed`` (both 0 by
  default: the ideal floor);
- **the bases**: each base's newest ``geometry_msgs/Twist`` is the twist its wheels track
  (:meth:`TwinPhysics.set_twist`) from the next physics step on. A base that has had no command
  for ``command_timeout_s`` (0.6 s, the Kobuki driver's own ``cmd_vel`` timeout) stops, as the
  real driver does.

Nothing else differs from the floor, so the bridge cannot tell the two apart. On top, for
evaluation and tests: :attr:`TwinNode.outcome` (the twin's own outcome, the first non-None
:meth:`TwinPhysics.outcome`, with ``on_outcome`` called once from the physics thread),
:meth:`TwinNode.pause_publishing` (motion capture drops out while the physics goes on), the
trajectory (:attr:`TwinNode.trajectory`, one row per published pose; the bases' and the grips'
forces per capture in :attr:`TwinNode.base_trajectory` and :attr:`TwinNode.grip_forces`), the
MuJoCo viewer kept in step where one is open (:meth:`TwinPhysics.open_viewer`), the e-stop and
joystick publishers of the floor (:attr:`TwinNode.floor`), and the twin's states every
``snapshot_every_s`` for frames drawn afterwards (:attr:`TwinNode.snapshots`; drawing a frame
takes longer than a capture period).

Real time: the thread advances the physics to the wall-clock time elapsed since :meth:`start`
before each capture, with the bases' twists as they stood at the start of that stretch, and
sleeps until the next capture is due. A stretch that ran late is caught up at once (the physics
runs 50-100 times faster than real time), so the physics clock never drifts from the wall clock.
"""

from __future__ import annotations

import math
import threading
import time
from collections import deque
from collections.abc import Callable

import numpy as np

from cocarry.robot.ros1 import Ros1Floor
from cocarry.robot.transport import BASES
from cocarry.robot.twin_physics import TwinPhysics

DEFAULT_RATE_HZ = 120.0  # motion capture (OptiTrack / Vicon run 100-360 Hz)
COMMAND_TIMEOUT_S = 0.6  # the Kobuki driver stops a base whose cmd_vel went quiet this long


class TwinNode:
    """The twin on ROS (module docstring). ``master_uri`` is the ROS master (default
    ``$ROS_MASTER_URI``); ``snapshot_every_s`` > 0 keeps the twin's state
    (:meth:`TwinPhysics.state`) that often, in :attr:`snapshots` as (physics time, qpos).
    :meth:`start` begins, :meth:`stop` ends (it also closes the topics); a node runs once."""

    def __init__(
        self,
        twin: TwinPhysics,
        *,
        master_uri: str | None = None,
        rate_hz: float = DEFAULT_RATE_HZ,
        latency_s: float = 0.0,
        noise_m: float = 0.0,
        noise_rad: float = 0.0,
        seed: int = 0,
        command_timeout_s: float = COMMAND_TIMEOUT_S,
        on_outcome: Callable[[str], None] | None = None,
        snapshot_every_s: float = 0.0,
    ) -> None:
        for name, value, low in (
            ("rate_hz", rate_hz, 0.0),
            ("command_timeout_s", command_timeout_s, 0.0),
        ):
            if not (math.isfinite(value) and value > low):
                raise ValueError(f"twin node {name} must be > {low:g}, got {value!r}")
        for name, value in (
            ("latency_s", latency_s),
            ("noise_m", noise_m),
            ("noise_rad", noise_rad),
            ("snapshot_every_s", snapshot_every_s),
        ):
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"twin node {name} must be >= 0, got {value!r}")
        self.twin = twin
        self.period_s = 1.0 / rate_hz
        self.latency_s = float(latency_s)
        self.noise = np.array([noise_m, noise_m, noise_rad], dtype=np.float64)
        self.command_timeout_s = float(command_timeout_s)
        self.on_outcome = on_outcome
        self.snapshot_every_s = float(snapshot_every_s)
        self.floor = Ros1Floor(twin.calibration, master_uri)
        self.outcome: str | None = None
        self.outcome_time_s: float | None = None  # physics time of the outcome (s)
        self.trajectory: list[np.ndarray] = []  # [t, x, y, yaw] of each published pose
        self.base_trajectory: list[np.ndarray] = []  # [t, robot x y yaw, human x y yaw]
        self.grip_forces: list[np.ndarray] = []  # [t, robot along, lateral, human along, lateral]
        self.snapshots: list[tuple[float, np.ndarray]] = []
        self._rng = np.random.default_rng(seed)
        self._stop = threading.Event()
        self._paused = threading.Event()
        self._thread: threading.Thread | None = None
        self._error: BaseException | None = None

    # -- control ----------------------------------------------------------------------------

    def start(self) -> None:
        """Start the physics and motion-capture thread (the twin as it was last reset)."""
        if self._thread is not None:
            raise RuntimeError("a TwinNode runs once; make a new one")
        self._thread = threading.Thread(target=self._run, name="cocarry-twin", daemon=True)
        self._thread.start()

    def pause_publishing(self, paused: bool = True) -> None:
        """Stop (True) or resume (False) publishing poses; the physics keeps running."""
        if paused:
            self._paused.set()
        else:
            self._paused.clear()

    def stop(self) -> None:
        """Stop the thread, close the topics, and re-raise what the thread died of, if any (once;
        calling it again does nothing)."""
        if self._stop.is_set():
            return
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
        self.floor.close()
        if self._error is not None:
            raise self._error

    def connected(self) -> bool:
        """Whether a bridge has subscribed to the pose and joystick topics and publishes both
        bases' commands (see :meth:`Ros1Floor.connected`)."""
        return self.floor.connected()

    # -- the thread -------------------------------------------------------------------------

    def _commands(self, now: float) -> dict[str, tuple[float, float]]:
        """Each base's twist: the newest received one, or zero when none came for the timeout."""
        out = {}
        for base in BASES:
            got = self.floor.twists[base]
            last = got[-1] if got else None
            if last is None or now - last[0] > self.command_timeout_s:
                out[base] = (0.0, 0.0)
            else:
                out[base] = (last[1], last[2])
        return out

    def _run(self) -> None:
        try:
            self._loop()
        except BaseException as exc:  # reported by stop(); the bases get no more physics
            self._error = exc

    def _loop(self) -> None:
        twin, floor = self.twin, self.floor
        pending: deque[tuple[float, float, np.ndarray]] = deque()  # (due, stamp, pose)
        start_wall = time.monotonic()
        start_ros = floor.now()
        sim_start = twin.time
        next_capture = 0.0
        next_snapshot = 0.0
        while not self._stop.is_set():
            elapsed = time.monotonic() - start_wall
            for base, (linear, angular) in self._commands(start_ros + elapsed).items():
                twin.set_twist(base, linear, angular)
            twin.advance(sim_start + elapsed - twin.time)
            t = twin.time - sim_start
            pose = twin.table_pose()
            poses = twin.base_poses()
            self.base_trajectory.append(np.concatenate([[t], poses["robot"], poses["human"]]))
            grips = twin.grip_forces()
            self.grip_forces.append(np.concatenate([[t], grips["robot"][:2], grips["human"][:2]]))
            if self.outcome is None:
                outcome = twin.outcome()
                if outcome is not None:
                    self.outcome, self.outcome_time_s = outcome, t
                    if self.on_outcome is not None:
                        self.on_outcome(outcome)
            if not self._paused.is_set():
                noisy = pose + self._rng.normal(0.0, 1.0, 3) * self.noise
                pending.append((start_ros + t + self.latency_s, start_ros + t, noisy))
                self.trajectory.append(np.concatenate([[t], noisy]))
            now_ros = floor.now()
            while pending and pending[0][0] <= now_ros:
                _, stamp, p = pending.popleft()
                floor.publish_pose(float(p[0]), float(p[1]), float(p[2]), stamp=stamp)
            twin.sync_viewer()
            if self.snapshot_every_s > 0 and t >= next_snapshot:
                self.snapshots.append((t, twin.state()))
                next_snapshot += self.snapshot_every_s
            next_capture += self.period_s
            delay = next_capture - (time.monotonic() - start_wall)
            if delay > 0:
                self._stop.wait(delay)
            elif -delay > self.period_s:  # late by more than a capture: skip the missed ones
                next_capture = time.monotonic() - start_wall
