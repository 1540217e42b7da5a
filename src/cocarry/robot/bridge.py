"""The robot bridge: a cocarry partner drives a real (or twin) robot base through ROS.

Each tick (``rate_hz``, 30 by default: the planner's frame rate) :meth:`Bridge.tick`:

1. reads the transport (:mod:`cocarry.robot.transport`): the newest table pose, joystick
   message and e-stop state;
2. turns the floor pose into the planner's world (:meth:`Calibration.pose_to_planner`) and
   estimates the table's velocity from successive poses (:class:`VelocityFilter`);
3. ends the episode when the table touches the goal ("success"), an obstacle ("obstacle"),
   leaves the planner's window ("wall", the simulator's rule, :func:`cocarry.sim.geometry.
   classify`) or the floor's fence (a base or the centre outside ``fence_m``, also "wall");
4. asks the robot partner for its force with the observation the simulator's episodes give
   (:func:`cocarry.partners.protocol.observation`: time, step, pose, velocity, its own last
   applied force, and the other end's for partners that want it; the answer through
   :func:`~cocarry.partners.protocol.checked_action`), and the human end's force from the
   joystick (:meth:`JoyMapping.force`) or from a partner (``human``, for dry runs);
5. turns both forces into base twists (:class:`cocarry.robot.admittance.Admittance`: the
   simulated table's dynamics as the virtual model), passes them through the safety layer
   (:mod:`cocarry.robot.safety`) and publishes both.

Twists are zero, on both bases, with a stop reason, when the safety layer stops them, while the
robot partner is in its fallback (a partner with ``planning_stats()`` whose ``fallback_frames``
grew during this tick's ``act``: the VRNN planner has no fresh plan and would only comply with
its partner), when the episode has ended, and when :meth:`Bridge.run` leaves for any reason:
the end of ``duration_s``, Ctrl+C (SIGINT) or SIGTERM (both raise ``KeyboardInterrupt``, which
``run`` re-raises after stopping), or any exception (re-raised after stopping). The zero twists
are published before anything else happens on the way out.

Everything after the first pose is recorded as a cocarry :class:`~cocarry.data.episode.Episode`
(:class:`~cocarry.data.recorder.EpisodeRecorder`): ``states`` the measured planner-world states,
``actions`` the forces both ends applied (zero on ticks whose twists were zeroed), rewards and
interaction forces as the simulator computes them, the robot partner's plans, ``source``
"robot", and ``extra["robot"]``: the calibration, the stop reasons (runs of ticks), why the run
ended, the twists sent each tick and the command latency. An episode that did not end at the
goal, an obstacle or the fence is a "timeout". The episode's ``dt`` is the tick.

The **command latency** of a tick is the time from the arrival of the pose it used to the
publication of its twists (transport clock); :attr:`Bridge.latencies_s` holds one per tick with
a pose.
"""

from __future__ import annotations

import math
import signal
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from cocarry.data.recorder import EpisodeRecorder
from cocarry.partners.protocol import Partner, checked_action, observation
from cocarry.robot import safety
from cocarry.robot.admittance import Admittance
from cocarry.robot.calibration import Calibration
from cocarry.robot.safety import SafeCommand, SafetyLayer, fence_excess
from cocarry.robot.transport import BASES, PoseSample, Transport
from cocarry.sim import dynamics, geometry
from cocarry.sim.angles import wrap_to_pi
from cocarry.sim.scenario import Scenario

DEFAULT_RATE_HZ = 30.0  # the planner's frame rate (cocarry.sim.scenario.DEFAULT_DT)
DEFAULT_VELOCITY_TAU_S = 0.1  # smooths motion-capture jitter; lags the velocity by ~3 frames
INTERRUPT = "interrupt"
ERROR = "error"
DURATION = "duration"
REQUESTED = "requested"


class VelocityFilter:
    """The table's velocity [vx, vy, omega] (px/s, px/s, rad/s, planner world) from successive
    planner poses: the finite difference between each new pose and the previous one (heading
    change wrapped to (-pi, pi]) over their stamps' interval, through a first-order low-pass
    filter of time constant ``tau_s`` (gain ``1 - exp(-interval / tau_s)``, so the filter's
    behaviour does not depend on the pose rate). A pose with the same stamp as the last one
    changes nothing; the first pose gives zero velocity."""

    def __init__(self, tau_s: float = DEFAULT_VELOCITY_TAU_S) -> None:
        if not tau_s > 0:
            raise ValueError(f"velocity filter time constant must be > 0 s, got {tau_s!r}")
        self.tau_s = float(tau_s)
        self.velocity = np.zeros(3)
        self._last: tuple[float, np.ndarray] | None = None

    def update(self, pose_px: np.ndarray, stamp: float) -> np.ndarray:
        """Take the pose (3,) captured at ``stamp`` (s); returns the filtered velocity (3,)."""
        pose = np.asarray(pose_px, dtype=np.float64)
        if self._last is not None:
            t0, p0 = self._last
            interval = stamp - t0
            if interval <= 0:
                return self.velocity.copy()
            delta = pose - p0
            delta[2] = wrap_to_pi(delta[2])
            gain = 1.0 - math.exp(-interval / self.tau_s)
            self.velocity = self.velocity + gain * (delta / interval - self.velocity)
        self._last = (stamp, pose.copy())
        return self.velocity.copy()


@dataclass(frozen=True)
class Tick:
    """What one :meth:`Bridge.tick` did: the ``twists`` (2, 2) published (robot, human rows;
    linear m/s, angular rad/s), the stop ``reasons`` (empty when they went through), the
    step it recorded (None before the first pose or after the end) and the episode's
    ``outcome`` once it has ended."""

    twists: np.ndarray
    reasons: tuple[str, ...]
    step: int | None
    outcome: str | None


class Bridge:
    """One run of a partner on the robots (see the module docstring).

    ``robot``: the partner driving the robot end. ``human``: a partner for the human end, or
    None for the joystick (teleoperation: the joystick's watchdog and dead-man switch apply).
    ``scenario``: the map scenario whose goal and obstacles the planner uses where the
    calibration file names none (:meth:`Calibration.scenario`); the start is the first
    measured pose. ``names``: who held each end, for the episode. ``out_dir``: where the episode
    is written when the run ends (None: not written). ``rate_hz``: ticks per second (default
    30, the planner's frame rate). ``velocity_tau_s``: the :class:`VelocityFilter`'s time
    constant. The caller makes and closes the partners and the transport."""

    def __init__(
        self,
        calibration: Calibration,
        transport: Transport,
        robot: Partner,
        human: Partner | None = None,
        *,
        scenario: Scenario | None = None,
        rate_hz: float = DEFAULT_RATE_HZ,
        velocity_tau_s: float = DEFAULT_VELOCITY_TAU_S,
        names: tuple[str, str] = ("robot", "joy"),
        seed: int | None = None,
        out_dir: str | Path | None = None,
    ) -> None:
        if not (math.isfinite(rate_hz) and rate_hz > 0):
            raise ValueError(f"bridge rate must be > 0 Hz, got {rate_hz!r}")
        self.calibration = calibration
        self.transport = transport
        self.robot, self.human = robot, human
        self.map_scenario = scenario
        self.dt = 1.0 / rate_hz
        self.names = names
        self.seed = seed
        self.safety = SafetyLayer(calibration, self.dt)
        self.admittance = Admittance(calibration, self.dt)
        self.velocity = VelocityFilter(velocity_tau_s)
        self.recorder = EpisodeRecorder(out_dir) if out_dir is not None else None
        self.scenario: Scenario | None = None  # the planner's scenario, from the first pose
        self.outcome: str | None = None
        self.end_reason: str | None = None
        self.episode_path: Path | None = None
        self.latencies_s: list[float] = []
        self.last_tick: Tick | None = None
        self.steps = 0
        self._stop_requested = threading.Event()
        self._records: list[tuple[np.ndarray, np.ndarray, float, float, np.ndarray | None]] = []
        self._twists: list[list[float]] = []
        self._reasons: list[tuple[str, ...]] = []
        self._state = np.zeros(6)
        self._last = {"robot": np.zeros(2), "human": np.zeros(2)}
        self._fallbacks = 0
        self._robot_pf = bool(getattr(robot, "wants_partner_force", False))
        self._human_pf = bool(getattr(human, "wants_partner_force", False))
        _warm_up_kernels()

    # -- one tick ---------------------------------------------------------------------------

    def tick(self) -> Tick:
        """One control cycle (module docstring), without waiting."""
        tr = self.transport
        now = tr.now()
        pose = tr.latest_pose()
        joy = tr.latest_joy() if self.human is None else None
        reasons = self.safety.stop_reasons(
            now, pose, joy, tr.estop(), teleoperated=self.human is None
        )
        if self.outcome is not None or pose is None:
            return self._publish(self.safety.stop(*(reasons or [safety.EPISODE_END])), pose, None)
        if self.scenario is None:
            self._start(pose)
        state = self._measure(pose)
        outcome = self._outcome(state, pose)
        if outcome is not None:
            self.outcome, self.end_reason = outcome, outcome
            self._state = state
            return self._publish(self.safety.stop(safety.EPISODE_END), pose, None)
        a_r, in_fallback = self._robot_force(state)
        a_h = self._human_force(state, joy)
        if in_fallback:
            reasons.append(safety.FALLBACK)
        twists = self.admittance.step(state[:3], pose.yaw, a_r, a_h)
        cmd = self.safety.command(twists, pose, reasons)
        if cmd.reasons:  # the bases stand still: so do the applied forces and the virtual table
            a_r, a_h = np.zeros(2), np.zeros(2)
            self.admittance.reset()
        step = self.steps
        self._record(state, a_r, a_h)
        self._last = {"robot": a_r, "human": a_h}
        self.steps += 1
        return self._publish(cmd, pose, step)

    def _start(self, pose: PoseSample) -> None:
        """The episode starts at the first pose: the planner's scenario, partners reset."""
        cal = self.calibration
        start = cal.pose_to_planner([pose.x, pose.y, pose.yaw])
        sc = cal.scenario(self.map_scenario, start_px=start)
        self.scenario = Scenario(
            table_init=sc.table_init,
            goal=sc.goal,
            obstacles=sc.obstacles,
            obstacle_sizes=sc.obstacle_sizes,
            window=sc.window,
            dt=self.dt,
            name=sc.name,
            map_set=sc.map_set,
        )
        self.robot.reset(self.scenario.to_dict())
        if self.human is not None:
            self.human.reset(self.scenario.to_dict())
        self._packed = geometry.as_packed(self.scenario)

    def _measure(self, pose: PoseSample) -> np.ndarray:
        """The planner-world state [x, y, theta, vx, vy, omega] of the measured pose."""
        p = self.calibration.pose_to_planner([pose.x, pose.y, pose.yaw])
        v = self.velocity.update(p, pose.stamp)
        return np.concatenate([p, v])

    def _outcome(self, state: np.ndarray, pose: PoseSample) -> str | None:
        code = int(geometry.classify(state[None, :3], self._packed, parallel=False)[0])
        if code != geometry.NONE:
            return geometry.OUTCOME_NAMES[code]
        cal = self.calibration
        floor = np.array([pose.x, pose.y, pose.yaw])
        points = np.vstack([cal.handles_m(floor), floor[None, :2]])
        if np.any(fence_excess(points, cal.fence_m) > 0):
            return "wall"
        return None

    def _robot_force(self, state: np.ndarray) -> tuple[np.ndarray, bool]:
        """The robot partner's force and whether it acted in its fallback."""
        robot = self.robot
        obs = observation(
            self.steps * self.dt,
            self.steps,
            state,
            self._last["robot"],
            self._last["human"] if self._robot_pf else None,
        )
        force = checked_action(robot, robot.act(obs), "robot")
        stats = getattr(robot, "planning_stats", None)
        if not callable(stats):
            return force, False
        fallbacks = int(stats().get("fallback_frames", 0))
        in_fallback, self._fallbacks = fallbacks > self._fallbacks, fallbacks
        return force, in_fallback

    def _human_force(self, state: np.ndarray, joy: Any) -> np.ndarray:
        if self.human is None:
            if joy is None:
                return np.zeros(2)
            return self.calibration.joy.force(joy.axes)
        obs = observation(
            self.steps * self.dt,
            self.steps,
            state,
            self._last["human"],
            self._last["robot"] if self._human_pf else None,
        )
        return checked_action(self.human, self.human.act(obs), "human")

    def _record(self, state: np.ndarray, a_r: np.ndarray, a_h: np.ndarray) -> None:
        action = np.concatenate([a_r, a_h])
        reward = float(geometry.shaped_reward(state[None, :2], self._packed, parallel=False)[0])
        f_int = float(dynamics.interaction_force(state[None, :3], action[None])[0])
        plan = getattr(self.robot, "last_plan", None)
        self._records.append(
            (state, action, reward, f_int, None if plan is None else np.array(plan, np.float64))
        )
        self._state = state

    def _publish(self, cmd: SafeCommand, pose: PoseSample | None, step: int | None) -> Tick:
        for i, base in enumerate(BASES):
            self.transport.publish(base, float(cmd.twists[i, 0]), float(cmd.twists[i, 1]))
        if pose is not None:
            self.latencies_s.append(self.transport.now() - pose.received)
        if step is not None:
            self._twists.append([round(float(v), 6) for v in cmd.twists.reshape(-1)])
            self._reasons.append(cmd.reasons)
        self.last_tick = Tick(cmd.twists, cmd.reasons, step, self.outcome)
        return self.last_tick

    # -- stopping ---------------------------------------------------------------------------

    def halt(self) -> None:
        """Publish zero twists to both bases now (each base tried even if the other fails)."""
        self.safety.stop(safety.SHUTDOWN)
        errors = []
        for base in BASES:
            try:
                self.transport.publish(base, 0.0, 0.0)
            except Exception as exc:  # the other base must still get its zero
                errors.append(exc)
        if errors:
            raise errors[0]

    def request_stop(self) -> None:
        """Ask :meth:`run` (on another thread) to stop the bases and end after this tick."""
        self._stop_requested.set()

    def rearm(self) -> bool:
        """Release a latched e-stop (only while the e-stop topic reads false); returns whether
        it was released."""
        return self.safety.estop.rearm()

    # -- the run ----------------------------------------------------------------------------

    def run(self, duration_s: float | None = None) -> Path | None:
        """Tick every ``dt`` until the episode ends, ``duration_s`` (s, from now) passes or
        :meth:`request_stop` is called, then stop both bases and record the episode; returns
        its path (None when no pose ever arrived or there is no ``out_dir``). Ctrl+C / SIGTERM
        and exceptions stop the bases, record what was run and are re-raised. Ticks that fall
        more than one tick behind are skipped, not run back to back: a late tick would only
        repeat the newest pose."""
        reason = DURATION
        try:
            with sigterm_interrupts():
                start = time.monotonic()
                due = start
                while self.outcome is None:
                    raise_if_terminated()
                    if self._stop_requested.is_set():
                        reason = REQUESTED
                        break
                    if duration_s is not None and time.monotonic() - start >= duration_s:
                        break
                    self.tick()
                    due += self.dt
                    ahead = due - time.monotonic()
                    if ahead > 0:
                        time.sleep(ahead)
                    elif -ahead > self.dt:
                        due = time.monotonic()
        except KeyboardInterrupt:
            reason = INTERRUPT
            raise
        except BaseException:
            reason = ERROR
            raise
        finally:
            self.halt()
            self.end_reason = self.outcome or reason
            self.episode_path = self.save()
        return self.episode_path

    def meta_extra(self) -> dict[str, Any]:
        """``extra["robot"]`` of the episode: calibration, stop reasons, end, twists, latency."""
        lat = np.asarray(self.latencies_s) * 1e3
        runs: list[list[Any]] = []
        for i, r in enumerate(self._reasons):
            label = "+".join(r)
            if runs and runs[-1][2] == label and runs[-1][1] == i - 1:
                runs[-1][1] = i
            elif label:
                runs.append([i, i, label])
        extra: dict[str, Any] = {
            "calibration": self.calibration.to_dict(),
            "calibration_file": self.calibration.source,
            "rate_hz": 1.0 / self.dt,
            "end_reason": self.end_reason,
            "stop_reasons": runs,
            "twists": self._twists,
            "latency_ms": {
                "p50": float(np.percentile(lat, 50)) if lat.size else None,
                "p99": float(np.percentile(lat, 99)) if lat.size else None,
                "max": float(lat.max()) if lat.size else None,
            },
        }
        stats = getattr(self.robot, "planning_stats", None)
        if callable(stats):
            extra["planner"] = stats()
        return extra

    def save(self) -> Path | None:
        """Write the episode recorded so far (None without ``out_dir`` or any step)."""
        if self.recorder is None or self.scenario is None or not self._records:
            return None
        meta = {
            "source": "robot",
            "participants": self.names,
            "seed": self.seed,
            "extra": {"robot": self.meta_extra()},
        }
        self.recorder.start(self.scenario, meta)
        for state, action, reward, f_int, plan in self._records:
            self.recorder.record(state, action, reward, f_int, plan)
        return self.recorder.finish(self.outcome or "timeout", self._state)


def _warm_up_kernels() -> None:
    """Call the simulator's compiled kernels a tick uses once (their first calls load caches,
    about half a second), so that the first tick is on time."""
    scene = Scenario(
        table_init=np.array([600.0, 300.0, 0.0]),
        goal=np.array([900.0, 300.0]),
        obstacles=np.array([[300.0, 300.0]]),
        obstacle_sizes=np.array([[40.0, 40.0]]),
    )
    packed = geometry.as_packed(scene)
    geometry.classify(scene.table_init[None], packed, parallel=False)
    geometry.shaped_reward(scene.table_init[None, :2], packed, parallel=False)
    dynamics.step(np.zeros((1, 6)), np.zeros((1, 4)))
    dynamics.interaction_force(np.zeros((1, 3)), np.zeros((1, 4)))


class _Sigterm:
    """Whether a SIGTERM came inside :func:`sigterm_interrupts`, until the outermost one is
    left (``depth``: how many are open)."""

    came = threading.Event()
    depth = 0


@contextmanager
def sigterm_interrupts() -> Iterator[None]:
    """While inside, SIGTERM raises ``KeyboardInterrupt`` as SIGINT does (main thread only).
    It is also remembered until the outermost such block is left, and
    :func:`raise_if_terminated` raises it again. Why: the interrupt lands in whatever the main
    thread runs, and code with a bare ``except:`` there (rospy has some) swallows it. One
    SIGTERM should still end the run."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def interrupt(signum: int, frame: Any) -> None:
        _Sigterm.came.set()
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGTERM, interrupt)
    _Sigterm.depth += 1
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)
        _Sigterm.depth -= 1
        if _Sigterm.depth == 0:
            _Sigterm.came.clear()


def raise_if_terminated() -> None:
    """``KeyboardInterrupt`` if a SIGTERM came inside :func:`sigterm_interrupts`, whether or
    not its first interrupt got through."""
    if _Sigterm.came.is_set():
        raise KeyboardInterrupt
