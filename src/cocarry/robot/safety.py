"""The safety layer between the admittance law and the bases: every rule a small piece.

A command is the two bases' twists, a (2, 2) array: row 0 the robot base, row 1 the human
base, columns (linear m/s, angular rad/s). Per bridge tick, :meth:`SafetyLayer.command` applies,
in this order:

1. **Stops** (the command becomes zero at once, both bases, with a reason from
   :data:`STOP_REASONS`):

   - ``estop``: the e-stop topic said stop. The stop is **latched** (:class:`EStopLatch`): it
     holds after the topic reads false again until :meth:`EStopLatch.rearm` is called, which
     succeeds only while the topic reads false.
   - ``no-pose`` / ``stale-pose``: no table pose yet, or the newest one was captured more than
     ``watchdog_s`` ago (:class:`Watchdog`; checked every tick, so the stop comes within one
     tick of the pose going stale).
   - ``no-joy`` / ``stale-joy`` / ``deadman``: only when the human end is teleoperated: no
     joystick message yet, the newest is older than ``watchdog_s``, or the dead-man button is
     not held (:func:`deadman_held`). The robot end stops too: both bases hold one table, and a
     robot driving on alone would drag the person's base behind it.
   - any reason the caller adds (the bridge: ``fallback`` while the planner has no fresh plan,
     ``episode-end``, ``shutdown``).

2. **Velocity limits** (:func:`clip_velocity`): the whole command is scaled by one factor so
   that every |linear| <= ``linear_mps`` and |angular| <= ``angular_rps``; one factor keeps
   the two bases moving the table together (clipping one base alone would twist it).
3. **Acceleration limits** (:func:`limit_acceleration`): the change from the last command
   sent is scaled by one factor so that no entry changes by more than ``linear_accel_mps2 *
   dt`` or ``angular_accel_rps2 * dt``. Stops (1.) and the fence (4.) bypass this: a safety
   stop is immediate and the bases' own controllers brake.
4. **Workspace fence** (:func:`fence_blocks`): where this tick's command would take each base
   (at its handle, moving along its heading) and the table centre (their mean) before the
   bases could stop: one tick, plus the watchdog's limit (the pose it was computed from may be
   that old), plus the braking distance at ``linear_accel_mps2``, kept :data:`FENCE_MARGIN_M`
   inside (what a compliant grasp gives as the bases brake under a moving table). If any of
   them would end up outside that, or further outside than it is now, the command is zeroed
   (``fence``). A command that brings a point back in is allowed, so a table stopped at the
   edge can be driven back.

A clean stop (:meth:`SafetyLayer.stop`) is the zero command, which the bridge publishes to both
bases.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from cocarry.robot.admittance import base_velocities
from cocarry.robot.calibration import Calibration, JoyMapping, Limits
from cocarry.robot.transport import JoySample, PoseSample

ESTOP = "estop"
NO_POSE = "no-pose"
STALE_POSE = "stale-pose"
NO_JOY = "no-joy"
STALE_JOY = "stale-joy"
DEADMAN = "deadman"
FENCE = "fence"
FALLBACK = "fallback"
EPISODE_END = "episode-end"
SHUTDOWN = "shutdown"
STOP_REASONS = (
    ESTOP,
    NO_POSE,
    STALE_POSE,
    NO_JOY,
    STALE_JOY,
    DEADMAN,
    FENCE,
    FALLBACK,
    EPISODE_END,
    SHUTDOWN,
)


def zero_command() -> np.ndarray:
    """The stop command: both bases' (linear, angular) = 0."""
    return np.zeros((2, 2))


def clip_velocity(command: ArrayLike, limits: Limits) -> np.ndarray:
    """``command`` (2, 2) scaled by the largest factor <= 1 that puts every linear speed within
    ``linear_mps`` and every turn rate within ``angular_rps``."""
    cmd = np.asarray(command, dtype=np.float64)
    peak = np.array([limits.linear_mps, limits.angular_rps])
    ratio = np.max(np.abs(cmd) / peak)
    return cmd / ratio if ratio > 1.0 else cmd.copy()


def limit_acceleration(
    command: ArrayLike, previous: ArrayLike, limits: Limits, dt: float
) -> np.ndarray:
    """``previous + s (command - previous)`` with the largest s <= 1 that changes no linear
    speed by more than ``linear_accel_mps2 * dt`` and no turn rate by more than
    ``angular_accel_rps2 * dt`` (``dt`` s, one tick)."""
    cmd = np.asarray(command, dtype=np.float64)
    prev = np.asarray(previous, dtype=np.float64)
    step = np.array([limits.linear_accel_mps2, limits.angular_accel_rps2]) * dt
    ratio = np.max(np.abs(cmd - prev) / step)
    return prev + (cmd - prev) / ratio if ratio > 1.0 else cmd.copy()


def fence_excess(points: ArrayLike, fence: ArrayLike) -> np.ndarray:
    """How far (m) each floor point (..., 2) lies outside the rectangle ``fence``
    [[xmin, ymin], [xmax, ymax]]: the largest overshoot over the two axes, 0 inside."""
    p = np.asarray(points, dtype=np.float64)
    f = np.asarray(fence, dtype=np.float64)
    over = np.maximum(f[0] - p, p - f[1])
    return np.maximum(over.max(axis=-1), 0.0)


def fence_blocks(
    points: ArrayLike,
    velocities: ArrayLike,
    fence: ArrayLike,
    dt: float,
    *,
    decel_mps2: float = math.inf,
    pose_age_s: float = 0.0,
    margin_m: float = 0.0,
) -> bool:
    """Whether moving the floor ``points`` (K, 2) at ``velocities`` (K, 2) (m/s) takes any of
    them outside ``fence`` or further outside than it is, before the bases could stop: the
    look-ahead is this tick (``dt`` s), the time the pose may already be old (``pose_age_s``,
    the watchdog's limit: the point may be that much further on) and the braking distance
    ``v^2 / (2 decel_mps2)``, kept ``margin_m`` inside the fence (module docstring)."""
    p = np.asarray(points, dtype=np.float64)
    v = np.asarray(velocities, dtype=np.float64)
    speed = np.linalg.norm(v, axis=-1, keepdims=True)
    after = p + v * (dt + pose_age_s) + v * speed / (2.0 * decel_mps2)
    inner = np.asarray(fence, dtype=np.float64) + [[margin_m, margin_m], [-margin_m, -margin_m]]
    now, then = fence_excess(p, inner), fence_excess(after, inner)
    return bool(np.any((then > 0.0) & (then > now)))


# Kept free inside the fence: the table swings a few mm on compliant grips as the bases brake
# (the twin's 300 N/m grips: 0.4 mm at 0.1 m/s), plus motion-capture noise.
FENCE_MARGIN_M = 0.02


@dataclass(frozen=True)
class Watchdog:
    """A message older than ``timeout_s`` is stale: ``stale(now, stamp)`` is true when there
    is no stamp (no message yet) or ``now - stamp > timeout_s`` (both on the transport's
    clock, s)."""

    timeout_s: float

    def stale(self, now: float, stamp: float | None) -> bool:
        return stamp is None or now - stamp > self.timeout_s


def deadman_held(joy: JoySample, mapping: JoyMapping) -> bool:
    """Whether the joystick message has the dead-man button held (a missing button: not
    held)."""
    i = mapping.deadman_button
    return i < len(joy.buttons) and joy.buttons[i] == 1


class EStopLatch:
    """The e-stop, latched: :meth:`update` with each reading of the e-stop topic (True = stop)
    engages it on the first True; it stays engaged until :meth:`rearm` is called while the
    latest reading is False."""

    def __init__(self) -> None:
        self.engaged = False
        self._reading = False

    def update(self, stop: bool) -> bool:
        """Take the topic's current reading; returns whether the latch is engaged."""
        self._reading = bool(stop)
        self.engaged = self.engaged or self._reading
        return self.engaged

    def rearm(self) -> bool:
        """Release the latch if the topic now reads False; returns whether it was released."""
        if self._reading:
            return False
        self.engaged = False
        return True


@dataclass(frozen=True)
class SafeCommand:
    """What the safety layer lets through: ``twists`` (2, 2) as published, and ``reasons``,
    the stop reasons when it was zeroed (empty when it went through, possibly limited)."""

    twists: np.ndarray
    reasons: tuple[str, ...]


class SafetyLayer:
    """All the rules of the module docstring for one run; ``dt`` is the tick (s). It keeps the
    last command it let through (:attr:`previous`), from which the acceleration limit counts."""

    def __init__(self, calibration: Calibration, dt: float) -> None:
        self.calibration = calibration
        self.dt = float(dt)
        self.watchdog = Watchdog(calibration.watchdog_s)
        self.estop = EStopLatch()
        self.previous = zero_command()

    def stop_reasons(
        self,
        now: float,
        pose: PoseSample | None,
        joy: JoySample | None,
        estop: bool,
        *,
        teleoperated: bool,
    ) -> list[str]:
        """Rule 1's reasons for this tick (empty: nothing stops the command)."""
        reasons = []
        if self.estop.update(estop):
            reasons.append(ESTOP)
        if pose is None:
            reasons.append(NO_POSE)
        elif self.watchdog.stale(now, pose.stamp):
            reasons.append(STALE_POSE)
        if teleoperated:
            if joy is None:
                reasons.append(NO_JOY)
            elif self.watchdog.stale(now, joy.stamp):
                reasons.append(STALE_JOY)
            elif not deadman_held(joy, self.calibration.joy):
                reasons.append(DEADMAN)
        return reasons

    def command(
        self, twists: ArrayLike, pose: PoseSample | None, reasons: list[str] | tuple[str, ...]
    ) -> SafeCommand:
        """Rules 2 to 4 on ``twists`` (2, 2) for a table at floor ``pose``, unless ``reasons``
        (rule 1's, and the caller's) stop it; returns what to publish and remembers it."""
        if reasons or pose is None:
            return self.stop(*(reasons or (NO_POSE,)))
        cal = self.calibration
        out = clip_velocity(twists, cal.limits)
        out = limit_acceleration(out, self.previous, cal.limits, self.dt)
        floor = np.array([pose.x, pose.y, pose.yaw])
        bases = cal.handles_m(floor)
        v = base_velocities(out, pose.yaw)
        points = np.vstack([bases, floor[None, :2]])
        velocities = np.vstack([v, v.mean(axis=0, keepdims=True)])
        if fence_blocks(
            points,
            velocities,
            cal.fence_m,
            self.dt,
            decel_mps2=cal.limits.linear_accel_mps2,
            pose_age_s=cal.watchdog_s,
            margin_m=FENCE_MARGIN_M,
        ):
            return self.stop(FENCE)
        self.previous = out
        return SafeCommand(out, ())

    def stop(self, *reasons: str) -> SafeCommand:
        """The clean stop: zero twists for both bases, with ``reasons``."""
        self.previous = zero_command()
        return SafeCommand(zero_command(), tuple(reasons))
