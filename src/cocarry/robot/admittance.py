"""The admittance law: two planner forces on the table's handles -> a twist for each base.

The table on the floor is made to move as the simulated table would under the same forces
(admittance control with the simulator's table as the virtual model), so the planner and any
simulated partner see on the floor the dynamics they were made for. Per tick of ``dt`` s:

1. **Virtual table** (:func:`virtual_velocity`, planner world): one step of the simulator's own
   dynamics (:func:`cocarry.sim.dynamics.step`, mass, damping, torque and angular-acceleration
   clip of :class:`~cocarry.sim.params.TableParams`) from the measured pose and the virtual
   velocity ``[vx, vy, omega]`` (px/s, px/s, rad/s) under the joint action [robot fx, fy,
   human fx, fy] ([-1, 1], planner world frame, as partners return them) gives the new virtual
   velocity. The state is the virtual velocity alone (:class:`Admittance` holds it); the pose
   is always the measured one, so the torque acts about the real table's axis. The velocity
   relaxes to the force with the simulator's time constants (m / b = 1 s, I / d = 25 ms): the
   table does not jump to full speed.
2. **On the floor** (:func:`floor_table_twist`): the centre's velocity ``v_c`` (m/s,
   :meth:`Calibration.vector_to_floor`) and the turn rate ``omega`` (rad/s counter-clockwise,
   through :attr:`Calibration.yaw_sign`), scaled by the calibration's gains over
   :func:`simulator_gains` (the default file's gains are the simulator's: scale 1). The gains
   are steady-state ones: both ends pushing fully along one direction settle the centre at
   ``mps_per_unit_force`` m/s; one end pushing fully across the table, the other not at all,
   settles the turn at ``rad_per_s_per_unit_torque`` rad/s.

Then everything is on the **floor** (metres, radians), for a table at yaw ``yaw`` with handles
``L`` = ``handle_offset_m`` from its centre: the robot handle at ``c + L a``, the human handle at
``c - L a``, ``a = (cos yaw, sin yaw)`` the table axis and ``n = (-sin yaw, cos yaw)`` its left
normal.

3. **Handle velocities** (:func:`handle_velocities`), the rigid table's:
   ``u_r = v_c + omega L n``, ``u_h = v_c - omega L n``.
4. **Base twists** (:func:`base_twists`). Each base holds its handle facing outwards along the
   table axis, away from the centre (:data:`BASE_FACING_RAD`: the robot base's heading is
   ``yaw``, the human base's ``yaw + pi``). A differential-drive base cannot move sideways, so
   it drives the component of its handle's velocity along its heading ``h`` and turns to take
   up the lateral component, the point-ahead law with look-ahead distance ``L``::

       linear  = u . h                                   (m/s, forward)
       angular = (u . n_b) / L                           (rad/s)

   with ``n_b`` the base's left normal (``n`` for the robot base, ``-n`` for the human base).
   The look-ahead ``L``, the handle's distance from the table centre, is the one that makes a
   pure turn of the table turn both bases with it (``angular = omega``: they stay along its
   axis), while a sideways translation, which neither base can drive at once, turns each
   base's front towards the motion, after which ``linear`` carries it there. (Bases facing the
   table centre cannot have both: with a look-ahead of ``L`` they would counter-rotate under a
   turn, with ``-L`` steer away from a sideways motion.)

The law assumes each base's heading is the table axis (the table pose is all the bridge
measures); a compliant grasp (a wrist, springs) takes up the difference while bases turn.
Functions are pure and take arrays (leading dimensions broadcast); :class:`Admittance` is the
one piece of state, the virtual velocity.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
from numpy.typing import ArrayLike

from cocarry.robot.calibration import AdmittanceGains, Calibration
from cocarry.sim import dynamics
from cocarry.sim.params import DEFAULT_PARAMS, TableParams

# Each base's heading relative to the table's yaw: both face outwards, away from the centre.
BASE_FACING_RAD = {"robot": 0.0, "human": math.pi}


def simulator_gains(
    pixels_per_metre: float, params: TableParams = DEFAULT_PARAMS
) -> AdmittanceGains:
    """The simulated table's steady-state gains on a floor of ``pixels_per_metre``: both ends
    pushing fully settle it at ``2 force_scale / b`` px/s, so ``k_v = 2 force_scale / (b ppm)``
    m/s; one end pushing fully across it turns it at ``(L/2) force_scale / d``, so ``k_w =
    L force_scale / (2 d)`` rad/s (b, d the linear and angular damping, L the moment arm;
    :func:`cocarry.sim.dynamics.torque_one`)."""
    return AdmittanceGains(
        mps_per_unit_force=2.0 * params.force_scale / (params.linear_damping * pixels_per_metre),
        rad_per_s_per_unit_torque=0.5 * params.length * params.force_scale / params.angular_damping,
    )


def virtual_velocity(
    velocity_px: ArrayLike,
    pose_px: ArrayLike,
    f_robot: ArrayLike,
    f_human: ArrayLike,
    dt: float,
    params: TableParams = DEFAULT_PARAMS,
) -> np.ndarray:
    """Step 1: the virtual velocity (..., 3) after one step of ``dt`` s of the simulator's
    dynamics from ``pose_px`` (..., 3) moving at ``velocity_px`` (..., 3) under the two planner
    forces (..., 2)."""
    pose = np.asarray(pose_px, dtype=np.float64)
    vel = np.asarray(velocity_px, dtype=np.float64)
    fr = np.asarray(f_robot, dtype=np.float64)
    fh = np.asarray(f_human, dtype=np.float64)
    shape = np.broadcast_shapes(pose.shape[:-1], vel.shape[:-1], fr.shape[:-1], fh.shape[:-1])
    state = np.concatenate(
        [np.broadcast_to(pose, (*shape, 3)), np.broadcast_to(vel, (*shape, 3))], axis=-1
    )
    action = np.concatenate(
        [np.broadcast_to(fr, (*shape, 2)), np.broadcast_to(fh, (*shape, 2))], axis=-1
    )
    p = params if params.dt == dt else replace(params, dt=dt)
    after, _ = dynamics.step(state.reshape(-1, 6), action.reshape(-1, 4), p)
    return after[:, 3:].reshape(*shape, 3)


def floor_table_twist(
    calibration: Calibration, velocity_px: ArrayLike, params: TableParams = DEFAULT_PARAMS
) -> tuple[np.ndarray, np.ndarray]:
    """Step 2: a planner velocity (..., 3) -> the centre's floor velocity (..., 2) (m/s) and
    the floor turn rate (...) (rad/s), scaled by the calibration's gains over the
    simulator's."""
    vel = np.asarray(velocity_px, dtype=np.float64)
    sim = simulator_gains(calibration.pixels_per_metre, params)
    gains = calibration.admittance
    v_c = calibration.vector_to_floor(vel[..., :2]) * (
        gains.mps_per_unit_force / sim.mps_per_unit_force
    )
    omega = (
        calibration.yaw_sign
        * vel[..., 2]
        * (gains.rad_per_s_per_unit_torque / sim.rad_per_s_per_unit_torque)
    )
    return v_c, omega


def base_headings(yaw: ArrayLike) -> np.ndarray:
    """Each base's heading (..., 2, 2) as a floor unit vector (robot, human) for a table at
    ``yaw``: ``yaw + BASE_FACING_RAD[base]``."""
    facing = np.array([BASE_FACING_RAD["robot"], BASE_FACING_RAD["human"]])
    angle = np.asarray(yaw, dtype=np.float64)[..., None] + facing
    return np.stack([np.cos(angle), np.sin(angle)], axis=-1)


def handle_velocities(
    v_c: ArrayLike, omega: ArrayLike, yaw: ArrayLike, handle_offset_m: float
) -> np.ndarray:
    """Step 3: the rigid table's handle velocities (..., 2, 2) (m/s): index 0 the robot
    handle, 1 the human handle."""
    yaw = np.asarray(yaw, dtype=np.float64)
    n = np.stack([-np.sin(yaw), np.cos(yaw)], axis=-1)
    turn = np.asarray(omega, dtype=np.float64)[..., None] * handle_offset_m * n
    v = np.asarray(v_c, dtype=np.float64)
    return np.stack([v + turn, v - turn], axis=-2)


def base_twists(handle_v: ArrayLike, yaw: ArrayLike, handle_offset_m: float) -> np.ndarray:
    """Step 4: handle velocities (..., 2, 2) (robot, human; m/s) -> base twists (..., 2, 2):
    ``[..., i, 0]`` the forward speed (m/s) and ``[..., i, 1]`` the turn rate (rad/s) of base
    i (0 robot, 1 human)."""
    u = np.asarray(handle_v, dtype=np.float64)
    heading = base_headings(yaw)
    left = np.stack([-heading[..., 1], heading[..., 0]], axis=-1)  # each base's left normal
    linear = np.sum(u * heading, axis=-1)
    angular = np.sum(u * left, axis=-1) / handle_offset_m
    return np.stack([linear, angular], axis=-1)


def twists_for_velocity(
    calibration: Calibration, yaw: ArrayLike, velocity_px: ArrayLike
) -> np.ndarray:
    """Steps 2 to 4: a planner table velocity (..., 3) on a table at floor ``yaw`` -> base
    twists (..., 2, 2) as :func:`base_twists` (before any safety limit)."""
    v_c, omega = floor_table_twist(calibration, velocity_px)
    u = handle_velocities(v_c, omega, yaw, calibration.handle_offset_m)
    return base_twists(u, yaw, calibration.handle_offset_m)


def base_velocities(twists: ArrayLike, yaw: ArrayLike) -> np.ndarray:
    """Where each base's twist (..., 2, 2) takes its base: the floor velocity (..., 2, 2)
    (m/s) of each base, its forward speed along its heading (:data:`BASE_FACING_RAD`); what
    the fence looks ahead with."""
    tw = np.asarray(twists, dtype=np.float64)
    return tw[..., 0:1] * base_headings(yaw)


class Admittance:
    """The law with its state, the virtual velocity (planner px/s, px/s, rad/s; zero at the
    start). :meth:`step` advances it one tick and returns the base twists; :meth:`reset`
    zeroes it, which the bridge does whenever the bases are stopped (they stand still, so the
    virtual table must too)."""

    def __init__(
        self, calibration: Calibration, dt: float, params: TableParams = DEFAULT_PARAMS
    ) -> None:
        self.calibration = calibration
        self.dt = float(dt)
        self.params = params
        self.velocity = np.zeros(3)

    def step(
        self, pose_px: ArrayLike, yaw: float, f_robot: ArrayLike, f_human: ArrayLike
    ) -> np.ndarray:
        """The base twists (2, 2) for the planner forces on a table measured at ``pose_px``
        (planner) / floor ``yaw``; the virtual velocity moves on one tick."""
        self.velocity = virtual_velocity(
            self.velocity, pose_px, f_robot, f_human, self.dt, self.params
        )
        return twists_for_velocity(self.calibration, yaw, self.velocity)

    def reset(self) -> None:
        self.velocity = np.zeros(3)
