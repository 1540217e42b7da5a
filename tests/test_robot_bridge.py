"""The robot bridge without ROS: calibration, admittance law, safety rules and the bridge loop
on the in-memory LoopbackTransport (with a fake clock, so every watchdog is exact)."""

from __future__ import annotations

import math
import os
import signal
import socket
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
import yaml

from cocarry.data.episode import load_episode
from cocarry.partners.protocol import make_partner
from cocarry.robot import safety
from cocarry.robot.admittance import (
    BASE_FACING_RAD,
    Admittance,
    base_velocities,
    floor_table_twist,
    handle_velocities,
    simulator_gains,
    twists_for_velocity,
    virtual_velocity,
)
from cocarry.robot.bridge import Bridge, VelocityFilter, raise_if_terminated, sigterm_interrupts
from cocarry.robot.calibration import (
    Calibration,
    CalibrationError,
    JoyMapping,
    load_calibration,
    parse_calibration,
)
from cocarry.robot.safety import (
    EStopLatch,
    SafetyLayer,
    Watchdog,
    clip_velocity,
    deadman_held,
    fence_blocks,
    limit_acceleration,
)
from cocarry.robot.transport import JoySample, LoopbackTransport, PoseSample, Transport
from cocarry.sim import dynamics
from cocarry.sim.params import DEFAULT_PARAMS
from cocarry.sim.scenario import Scenario
from cocarry.ui.cli import main

DEFAULT = load_calibration()
DT = 1.0 / 30.0


def default_dict() -> dict:
    return DEFAULT.to_dict()


def calibration(**changes) -> Calibration:
    data = default_dict()
    data.update(changes)
    return parse_calibration(data, "test.yaml")


# -- calibration ------------------------------------------------------------------------------

AXES = [("+x", "-y"), ("+x", "+y"), ("-y", "+x"), ("+y", "-x"), ("-x", "-y")]


@pytest.mark.parametrize("axes", AXES)
def test_pose_round_trips_for_every_axis_mapping(axes):
    cal = calibration(
        axes={"x": axes[0], "y": axes[1]}, origin_m=[1.5, -2.0], heading_offset_rad=0.7
    )
    rng = np.random.default_rng(0)
    floor = np.column_stack(
        [rng.uniform(-5, 5, 50), rng.uniform(-5, 5, 50), rng.uniform(-math.pi, math.pi, 50)]
    )
    planner = cal.pose_to_planner(floor)
    assert np.all((planner[:, 2] >= 0) & (planner[:, 2] < 2 * math.pi))
    back = cal.pose_to_floor(planner)
    np.testing.assert_allclose(back[:, :2], floor[:, :2], atol=1e-12)
    np.testing.assert_allclose(np.cos(back[:, 2] - floor[:, 2]), 1.0, atol=1e-12)
    v = rng.normal(size=(50, 2))
    np.testing.assert_allclose(cal.vector_to_floor(cal.vector_to_planner(v)), v, atol=1e-12)


@pytest.mark.parametrize("axes", AXES)
def test_planner_handles_land_on_the_floor_handles(axes):
    """The planner's theta convention (robot end at (cos th, -sin th)) and the floor's yaw
    agree: the simulator's handles map onto the calibration's handles."""
    cal = calibration(
        axes={"x": axes[0], "y": axes[1]},
        table={"handle_offset_m": DEFAULT_PARAMS.handle_offset / 200.0},
    )
    floor = np.array([[2.0, 1.0, 0.4], [3.0, 2.0, -2.5], [1.0, 1.5, 3.0]])
    planner = cal.pose_to_planner(floor)
    robot_px, human_px = dynamics.handle_positions(planner)
    handles = cal.handles_m(floor)
    np.testing.assert_allclose(
        cal.pose_to_floor(np.c_[robot_px, planner[:, 2]])[:, :2], handles[:, 0]
    )
    np.testing.assert_allclose(
        cal.pose_to_floor(np.c_[human_px, planner[:, 2]])[:, :2], handles[:, 1]
    )


def test_default_calibration_is_the_simulator_world_on_a_6_by_3_m_floor():
    assert DEFAULT.pixels_per_metre == 200.0
    np.testing.assert_allclose(DEFAULT.pose_to_planner([1.0, 2.0, 0.3]), [200.0, 200.0, 0.3])
    np.testing.assert_allclose(DEFAULT.pose_to_floor([1200.0, 600.0, 0.0]), [6.0, 0.0, 0.0])
    assert DEFAULT.yaw_sign == 1.0
    assert DEFAULT.handle_offset_m == pytest.approx(DEFAULT_PARAMS.handle_offset / 200.0)


def test_yaw_rate_sign_follows_the_axes():
    for axes in AXES:
        cal = calibration(axes={"x": axes[0], "y": axes[1]})
        a, b = cal.pose_to_planner([[0, 0, 0.10], [0, 0, 0.11]])[:, 2]
        assert np.sign(math.remainder(b - a, 2 * math.pi)) == cal.yaw_rate_to_planner(1.0)


def test_scenario_takes_the_floor_goal_and_obstacles_and_lays_them_back_out():
    cal = calibration(goal_m=[5.0, 1.0], obstacles_m=[{"centre": [3.0, 2.0], "size": [0.5, 0.25]}])
    sc = cal.scenario(None, start_px=[100.0, 300.0, 0.0])
    np.testing.assert_allclose(sc.goal, [1000.0, 400.0])
    np.testing.assert_allclose(sc.obstacles, [[600.0, 200.0]])
    np.testing.assert_allclose(sc.obstacle_sizes, [[100.0, 50.0]])
    layout = cal.floor_layout(sc)
    np.testing.assert_allclose(layout.goal, [5.0, 1.0])
    np.testing.assert_allclose(layout.obstacles, [[3.0, 2.0]])
    np.testing.assert_allclose(layout.obstacle_sizes, [[0.5, 0.25]])
    np.testing.assert_allclose(layout.start, [0.5, 1.5, 0.0])
    np.testing.assert_allclose(layout.fence, [[0.1, 0.1], [5.9, 2.9]])


def test_scenario_falls_back_to_the_map_and_needs_a_goal():
    map_sc = Scenario(
        table_init=[100.0, 100.0, 0.0],
        goal=[900.0, 300.0],
        obstacles=[[500, 300]],
        obstacle_sizes=[[40, 40]],
        name="m",
    )
    sc = DEFAULT.scenario(map_sc)
    assert sc == map_sc
    assert calibration(obstacles_m=[]).scenario(map_sc).obstacles.shape == (0, 2)
    with pytest.raises(CalibrationError, match="goal_m"):
        DEFAULT.scenario(None)


def test_joy_mapping_inverts_y_and_round_trips():
    j = JoyMapping()
    np.testing.assert_allclose(j.force([0.5, 1.0]), [0.5, -1.0])  # stick forward = screen up
    np.testing.assert_allclose(j.force(j.axes_for([-0.3, 0.8])), [-0.3, 0.8])
    np.testing.assert_allclose(j.force([2.0]), [1.0, 0.0])  # clipped; a missing axis reads 0


BAD_FIELDS = [
    ({"pixels_per_metre": -1}, "pixels_per_metre"),
    ({"pixels_per_metre": "big"}, "pixels_per_metre"),
    ({"origin_m": [0.0]}, "origin_m"),
    ({"origin_m": [0.0, float("nan")]}, "origin_m[1]"),
    ({"axes": {"x": "+x", "y": "+x"}}, "axes"),
    ({"axes": {"x": "up", "y": "-y"}}, "axes.x"),
    ({"axes": {"x": "+x"}}, "axes.y"),
    ({"heading_offset_rad": True}, "heading_offset_rad"),
    ({"table": {"handle_offset_m": 0}}, "table.handle_offset_m"),
    ({"table": {"handle": 0.5}}, "table"),
    ({"bases": {"robot": {"cmd_vel": "no slash"}}}, "bases.robot.cmd_vel"),
    ({"bases": {"arm": {"cmd_vel": "/arm"}}}, "bases"),
    ({"topics": {"pose": "/robot/cmd_vel"}}, "topics"),
    ({"topics": {"joy": 5}}, "topics.joy"),
    ({"joy": {"deadman_button": -1}}, "joy.deadman_button"),
    ({"joy": {"axis_x": 1, "axis_y": 1}}, "joy"),
    ({"joy": {"invert_y": "yes"}}, "joy.invert_y"),
    ({"limits": {"linear_mps": 0.5}}, "limits.angular_rps"),
    ({"limits": {**default_dict()["limits"], "linear_mps": 0}}, "limits.linear_mps"),
    (
        {"admittance": {**default_dict()["admittance"], "mps_per_unit_force": -2}},
        "admittance.mps_per_unit_force",
    ),
    ({"watchdog_s": 0}, "watchdog_s"),
    ({"fence_m": [[0, 0], [0, 3]]}, "fence_m"),
    ({"fence_m": [[0, 0]]}, "fence_m"),
    ({"fence_m": [[0, 0], [6, "x"]]}, "fence_m[1][1]"),
    ({"goal_m": [1.0]}, "goal_m"),
    ({"obstacles_m": [{"centre": [1, 1], "size": [0, 1]}]}, "obstacles_m[0].size[0]"),
    ({"obstacles_m": [{"centre": [1, 1]}]}, "obstacles_m[0].size"),
    ({"obstacles_m": {"centre": [1, 1]}}, "obstacles_m"),
    ({"extra_field": 1}, ""),
]


@pytest.mark.parametrize(("change", "field"), BAD_FIELDS)
def test_every_bad_field_is_an_error_naming_the_file_and_the_field(tmp_path, change, field):
    data = {**default_dict(), **change}
    path = tmp_path / "cal.yaml"
    path.write_text(yaml.safe_dump(data))
    with pytest.raises(CalibrationError) as err:
        load_calibration(path)
    message = str(err.value)
    assert message.startswith(f"{path}: field '{field}")
    assert "\n" not in message


@pytest.mark.parametrize("missing", ["pixels_per_metre", "limits", "fence_m", "watchdog_s"])
def test_a_missing_required_field_is_named(tmp_path, missing):
    data = default_dict()
    del data[missing]
    path = tmp_path / "cal.yaml"
    path.write_text(yaml.safe_dump(data))
    with pytest.raises(CalibrationError, match=f"field '{missing}' is missing"):
        load_calibration(path)


def test_check_calibration_cli(tmp_path, capsys):
    good = tmp_path / "good.yaml"
    good.write_text(yaml.safe_dump(default_dict()))
    assert main(["robot", "check-calibration", str(good), "--map", "unseen"]) == 0
    out = capsys.readouterr().out
    assert "200 px per m" in out and "goal" in out
    bad = tmp_path / "bad.yaml"
    bad.write_text("pixels_per_metre: [1\n")
    assert main(["robot", "check-calibration", str(bad)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(bad) in err[0]
    assert main(["robot", "check-calibration", str(tmp_path / "missing.yaml")]) == 2


# -- admittance -------------------------------------------------------------------------------


def floor_force(cal: Calibration, f_floor) -> np.ndarray:
    """The planner force that points along the floor vector ``f_floor``."""
    return np.asarray(f_floor) @ cal.floor_axes


def settle(cal: Calibration, yaw: float, f_robot, f_human, ticks: int = 600) -> np.ndarray:
    """The base twists after ``ticks`` of constant forces on a table held at floor ``yaw``."""
    law = Admittance(cal, DT)
    pose = cal.pose_to_planner([3.0, 1.5, yaw])
    for _ in range(ticks):
        tw = law.step(pose, yaw, f_robot, f_human)
    return tw


def test_both_pushing_along_the_table_settle_at_the_speed_gain_without_turning():
    cal, yaw = DEFAULT, 0.6
    axis = np.array([math.cos(yaw), math.sin(yaw)])
    f = floor_force(cal, axis)
    first = Admittance(cal, DT).step(cal.pose_to_planner([3.0, 1.5, yaw]), yaw, f, f)
    tw = settle(cal, yaw, f, f)
    speed = cal.admittance.mps_per_unit_force
    # the robot base faces forwards (outwards), the human base backwards (outwards)
    np.testing.assert_allclose(tw[:, 0], [speed, -speed], rtol=1e-6)
    np.testing.assert_allclose(tw[:, 1], [0.0, 0.0], atol=1e-9)
    assert 0 < first[0, 0] < 0.05 * speed  # the virtual table gathers speed, it does not jump
    np.testing.assert_allclose(base_velocities(tw, yaw), [speed * axis] * 2, rtol=1e-6)
    faster = calibration(admittance={"mps_per_unit_force": 0.5, "rad_per_s_per_unit_torque": 1})
    np.testing.assert_allclose(settle(faster, yaw, f, f)[:, 0], [0.5, -0.5], rtol=1e-6)


def test_opposite_pushes_across_the_table_turn_both_bases_with_it():
    cal, yaw = DEFAULT, -1.1
    normal = np.array([-math.sin(yaw), math.cos(yaw)])
    half = 0.5 * normal  # half a push across each end: one unit of torque
    tw = settle(cal, yaw, floor_force(cal, half), floor_force(cal, -half), ticks=100)
    turn = cal.admittance.rad_per_s_per_unit_torque
    np.testing.assert_allclose(tw[:, 0], [0.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(tw[:, 1], [turn, turn], rtol=1e-3)  # counter-clockwise


def test_a_push_across_one_end_moves_that_end_most():
    cal, yaw = DEFAULT, 0.3
    normal = np.array([-math.sin(yaw), math.cos(yaw)])
    law = Admittance(cal, DT)
    for _ in range(30):
        law.step(cal.pose_to_planner([3.0, 1.5, yaw]), yaw, floor_force(cal, normal), [0, 0])
    v_c, omega = floor_table_twist(cal, law.velocity)
    assert omega > 0 and float(v_c @ normal) > 0
    u = handle_velocities(v_c, omega, yaw, cal.handle_offset_m)
    assert u[0] @ normal > abs(u[1] @ normal)


def test_squeezing_the_table_does_not_move_it():
    cal, yaw = DEFAULT, 2.0
    axis = np.array([math.cos(yaw), math.sin(yaw)])
    tw = settle(cal, yaw, floor_force(cal, -axis), floor_force(cal, axis), ticks=30)
    np.testing.assert_allclose(tw, np.zeros((2, 2)), atol=1e-12)


def test_a_sideways_push_turns_both_bases_towards_the_motion():
    cal, yaw = DEFAULT, 0.0
    f = floor_force(cal, [0.0, 1.0])  # floor +y, the table's left
    tw = settle(cal, yaw, f, f)
    np.testing.assert_allclose(tw[:, 0], [0.0, 0.0], atol=1e-9)
    rate = cal.admittance.mps_per_unit_force / cal.handle_offset_m
    # the robot base faces +x and turns counter-clockwise, the human base faces -x and turns
    # clockwise: each turns its front towards +y
    np.testing.assert_allclose(tw[:, 1], [rate, -rate], rtol=1e-6)
    for base, w in zip(("robot", "human"), tw[:, 1], strict=True):
        assert math.sin(BASE_FACING_RAD[base] + w * 0.01) > 0


def test_planner_up_is_floor_plus_y_with_the_default_axes():
    tw = settle(DEFAULT, math.pi / 2, [0.0, -1.0], [0.0, -1.0], ticks=30)
    v = base_velocities(tw, math.pi / 2)
    assert v[0, 1] > 0 and v[1, 1] > 0


def test_the_law_is_vectorised():
    rng = np.random.default_rng(1)
    yaw = rng.uniform(-3, 3, 7)
    pose = DEFAULT.pose_to_planner(np.c_[rng.uniform(1, 5, 7), rng.uniform(1, 2, 7), yaw])
    vel = rng.normal(size=(7, 3))
    fr, fh = rng.uniform(-1, 1, (7, 2)), rng.uniform(-1, 1, (7, 2))
    batch = virtual_velocity(vel, pose, fr, fh, DT)
    one = [virtual_velocity(*row, DT) for row in zip(vel, pose, fr, fh, strict=True)]
    np.testing.assert_allclose(batch, np.stack(one))
    tw = twists_for_velocity(DEFAULT, yaw, batch)
    one_tw = [twists_for_velocity(DEFAULT, y, b) for y, b in zip(yaw, batch, strict=True)]
    np.testing.assert_allclose(tw, np.stack(one_tw))


def test_the_virtual_table_is_the_simulated_table():
    assert simulator_gains(200.0) == DEFAULT.admittance
    rng = np.random.default_rng(2)
    state = np.array([[600.0, 300.0, 0.5, 0.0, 0.0, 0.0]])
    law = Admittance(DEFAULT, DT)
    for _ in range(90):
        action = rng.uniform(-1, 1, (1, 4))
        law.step(state[0, :3], DEFAULT.pose_to_floor(state[0, :3])[2], action[0, :2], action[0, 2:])
        state, _ = dynamics.step(state, action)
        np.testing.assert_allclose(law.velocity, state[0, 3:], atol=1e-9)
    law.reset()
    assert not law.velocity.any()


# -- safety rules -----------------------------------------------------------------------------

LIMITS = DEFAULT.limits


def test_velocity_limit_scales_the_whole_command():
    cmd = np.array([[1.0, 0.3], [-0.25, 3.0]])
    out = clip_velocity(cmd, LIMITS)
    assert np.all(np.abs(out[:, 0]) <= LIMITS.linear_mps + 1e-12)
    assert np.all(np.abs(out[:, 1]) <= LIMITS.angular_rps + 1e-12)
    np.testing.assert_allclose(out / out[0, 0], cmd / cmd[0, 0])  # same shape of motion
    small = np.array([[0.1, 0.1], [0.1, 0.1]])
    np.testing.assert_array_equal(clip_velocity(small, LIMITS), small)


def test_acceleration_limit_bounds_each_tick_and_gets_there():
    target = np.array([[0.5, 1.0], [-0.5, 1.0]])
    cmd = np.zeros((2, 2))
    for _ in range(100):
        new = limit_acceleration(target, cmd, LIMITS, DT)
        assert np.all(np.abs(new[:, 0] - cmd[:, 0]) <= LIMITS.linear_accel_mps2 * DT + 1e-12)
        assert np.all(np.abs(new[:, 1] - cmd[:, 1]) <= LIMITS.angular_accel_rps2 * DT + 1e-12)
        cmd = new
    np.testing.assert_allclose(cmd, target)


def test_fence_blocks_outward_and_allows_inward():
    fence = [[0.0, 0.0], [6.0, 3.0]]
    inside = np.array([[5.99, 1.0]])
    assert fence_blocks(inside, [[1.0, 0.0]], fence, DT)  # would leave
    assert not fence_blocks(inside, [[-1.0, 0.0]], fence, DT)
    assert not fence_blocks(inside, [[0.0, 1.0]], fence, DT)  # along the edge
    outside = np.array([[6.2, 1.0]])
    assert not fence_blocks(outside, [[-0.5, 0.0]], fence, DT)  # back in: allowed
    assert fence_blocks(outside, [[0.5, 0.0]], fence, DT)  # further out: not


def test_fence_looks_ahead_by_the_braking_distance_and_the_pose_age():
    """0.5 m/s towards the edge, 0.1 m away: one tick (17 mm) alone would not reach it, but
    braking at 1 m/s^2 takes 125 mm, and a pose 0.2 s old may be 100 mm further on."""
    fence = [[0.0, 0.0], [6.0, 3.0]]
    near = np.array([[5.9, 1.0]])
    assert not fence_blocks(near, [[0.5, 0.0]], fence, DT)
    assert fence_blocks(near, [[0.5, 0.0]], fence, DT, decel_mps2=1.0)
    assert fence_blocks(near, [[0.5, 0.0]], fence, DT, pose_age_s=0.2)
    assert not fence_blocks(near, [[0.5, 0.0]], fence, DT, pose_age_s=0.02)
    assert not fence_blocks(near, [[-0.5, 0.0]], fence, DT, decel_mps2=1.0, pose_age_s=0.1)
    # within the margin of the edge: creeping out is stopped, backing in is not
    edge = np.array([[5.99, 1.0]])
    assert not fence_blocks(edge, [[0.01, 0.0]], fence, DT)
    assert fence_blocks(edge, [[0.01, 0.0]], fence, DT, margin_m=0.02)
    assert not fence_blocks(edge, [[-0.01, 0.0]], fence, DT, margin_m=0.02)


def test_watchdog_deadman_and_estop_latch():
    dog = Watchdog(0.1)
    assert dog.stale(5.0, None)
    assert not dog.stale(5.0, 4.95)
    assert dog.stale(5.0, 4.89)
    j = JoyMapping(deadman_button=2)
    assert deadman_held(JoySample((0.0, 0.0), (0, 0, 1), 0.0), j)
    assert not deadman_held(JoySample((0.0, 0.0), (1, 1, 0), 0.0), j)
    assert not deadman_held(JoySample((0.0, 0.0), (1,), 0.0), j)  # no such button
    latch = EStopLatch()
    assert not latch.update(False)
    assert latch.update(True)
    assert not latch.rearm()  # still pressed
    assert latch.update(False)  # released: still latched
    assert latch.rearm() and not latch.engaged


def test_safety_layer_reasons():
    layer = SafetyLayer(DEFAULT, DT)
    pose = PoseSample(3.0, 1.5, 0.0, stamp=10.0, received=10.0)
    joy = JoySample((0.0, 0.0), (0, 0, 0, 0, 1), 10.0)
    assert layer.stop_reasons(10.05, pose, joy, False, teleoperated=True) == []
    assert layer.stop_reasons(10.05, None, None, False, teleoperated=False) == [safety.NO_POSE]
    assert layer.stop_reasons(10.2, pose, joy, False, teleoperated=False) == [safety.STALE_POSE]
    released = JoySample((0.0, 0.0), (0,) * 5, 10.0)
    assert layer.stop_reasons(10.0, pose, released, False, teleoperated=True) == [safety.DEADMAN]
    assert layer.stop_reasons(10.0, pose, None, False, teleoperated=True) == [safety.NO_JOY]
    assert safety.ESTOP in layer.stop_reasons(10.0, pose, joy, True, teleoperated=True)
    cmd = layer.command(np.full((2, 2), 0.3), pose, [safety.FALLBACK])
    assert cmd.reasons == (safety.FALLBACK,) and not cmd.twists.any()


# -- the bridge on the loopback transport -----------------------------------------------------


class Clock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


class Push:
    """A partner pushing a constant force; optionally raising at one step."""

    def __init__(self, force, fail_at: int | None = None, error: type = RuntimeError) -> None:
        self.force = np.asarray(force, dtype=np.float64)
        self.fail_at, self.error = fail_at, error
        self.observations: list[dict] = []

    def reset(self, scenario: dict) -> None:
        self.scenario = scenario

    def act(self, obs: dict) -> np.ndarray:
        self.observations.append(obs)
        if self.fail_at is not None and obs["step"] >= self.fail_at:
            raise self.error("partner failed")
        return self.force


class FallbackPlanner(Push):
    """A planner whose ``planning_stats`` reports a fallback frame on chosen steps."""

    def __init__(self, force, fallback_steps) -> None:
        super().__init__(force)
        self.fallback_steps = set(fallback_steps)
        self.fallbacks = 0
        self.last_plan = None

    def act(self, obs: dict) -> np.ndarray:
        self.fallbacks += obs["step"] in self.fallback_steps
        self.last_plan = np.tile(obs["table_pose"], (5, 1))
        return super().act(obs)

    def planning_stats(self) -> dict:
        return {"fallback_frames": self.fallbacks}


GOAL_FAR = [5.8, 2.8]  # far from the middle of the floor, so no episode ends by itself


def make_bridge(robot, human=None, cal=None, out_dir=None, **kw):
    cal = cal or calibration(goal_m=GOAL_FAR, obstacles_m=[])
    clock = Clock()
    tr = LoopbackTransport(clock=clock)
    assert isinstance(tr, Transport)
    bridge = Bridge(cal, tr, robot, human, out_dir=out_dir, **kw)
    return bridge, tr, clock


def step(bridge, tr, clock, pose=(3.0, 1.5, 0.0), joy=None, dt=DT):
    clock.t += dt
    if pose is not None:
        tr.put_pose(*pose)
    if joy is not None:
        tr.put_joy(*joy)
    return bridge.tick()


HELD = ([0.0, 0.0], [0, 0, 0, 0, 1])  # stick centred, dead-man (button 4) held


def test_bridge_drives_both_bases_and_records_the_episode(tmp_path):
    axis_force = [1.0, 0.0]  # planner +x = floor +x = the table axis at yaw 0
    bridge, tr, clock = make_bridge(Push(axis_force), Push(axis_force), out_dir=tmp_path)
    ticks = [step(bridge, tr, clock, pose=(3.0 + 0.001 * i, 1.5, 0.0)) for i in range(40)]
    last = ticks[-1].twists
    assert ticks[-1].reasons == ()
    # the admittance law's twists, within every limit, went out unchanged
    np.testing.assert_allclose(last, settle(DEFAULT, 0.0, axis_force, axis_force, ticks=40))
    assert last[0, 0] > 0.1 and last[1, 0] < -0.1  # forward along the table: robot base ahead
    assert tr.last_sent("robot") == pytest.approx((last[0, 0], 0.0))
    path = bridge.run(duration_s=0.0)  # nothing more to tick: stops and saves
    assert tr.last_sent("robot") == (0.0, 0.0) and tr.last_sent("human") == (0.0, 0.0)
    ep = load_episode(path)
    assert ep.source == "robot" and ep.n_steps == 40 and ep.outcome == "timeout"
    np.testing.assert_allclose(ep.states[5, :3], DEFAULT.pose_to_planner([3.005, 1.5, 0.0]))
    assert ep.states[20, 3] > 0  # the velocity estimate sees the table move along +x
    np.testing.assert_allclose(ep.actions[-1], [1.0, 0.0, 1.0, 0.0])
    robot = ep.extra["robot"]
    assert robot["end_reason"] == "duration"
    assert robot["calibration"]["pixels_per_metre"] == 200.0
    assert len(robot["twists"]) == 40 and robot["latency_ms"]["p50"] is not None
    assert len(bridge.latencies_s) >= 40


def test_observations_match_the_simulators():
    robot = make_partner("follower", "robot", np.random.default_rng(0))
    human = Push([0.0, -0.5])
    bridge, tr, clock = make_bridge(robot, human)
    for _ in range(3):
        step(bridge, tr, clock)
    obs = human.observations[-1]
    assert set(obs) == {"t", "step", "table_pose", "table_velocity", "own_last_action"}
    assert obs["step"] == 2 and obs["t"] == pytest.approx(2 * DT)
    np.testing.assert_allclose(obs["own_last_action"], [0.0, -0.5])
    # the follower reads the human's force from its "sensor" and pushes the same way
    np.testing.assert_allclose(bridge._last["robot"], [0.0, -0.5])


def test_velocity_filter_estimates_the_planner_velocity():
    f = VelocityFilter(tau_s=0.05)
    for i in range(60):
        v = f.update(np.array([10.0 * i * DT, 0.0, (6.2 + 0.5 * i * DT) % (2 * math.pi)]), i * DT)
    np.testing.assert_allclose(v, [10.0, 0.0, 0.5], rtol=1e-3)  # across the 2 pi wrap
    np.testing.assert_allclose(f.update(np.zeros(3), 59 * DT), v)  # same stamp: unchanged


def test_stale_pose_stops_within_the_watchdog():
    bridge, tr, clock = make_bridge(Push([1.0, 0.0]), Push([1.0, 0.0]))
    for _ in range(10):
        step(bridge, tr, clock)
    last_pose = tr.latest_pose().stamp
    stopped_at = None
    for _ in range(10):
        tick = step(bridge, tr, clock, pose=None)
        if not tick.twists.any():
            stopped_at = clock.t
            assert tick.reasons == (safety.STALE_POSE,)
            break
    assert stopped_at is not None
    assert stopped_at - last_pose <= DEFAULT.watchdog_s + DT + 1e-9
    assert tr.last_sent("robot") == (0.0, 0.0) and tr.last_sent("human") == (0.0, 0.0)
    assert step(bridge, tr, clock).reasons == ()  # a fresh pose: moving again


def test_deadman_released_stops_both_ends():
    bridge, tr, clock = make_bridge(Push([1.0, 0.0]))  # human end on the joystick
    tick = step(bridge, tr, clock)
    assert tick.reasons == (safety.NO_JOY,)
    for _ in range(5):
        tick = step(bridge, tr, clock, joy=([0.0, -1.0], [0, 0, 0, 0, 1]))
    assert tick.reasons == () and tick.twists.any()
    tick = step(bridge, tr, clock, joy=([0.0, -1.0], [0, 0, 0, 0, 0]))
    assert tick.reasons == (safety.DEADMAN,)
    assert not tick.twists.any()  # the robot end stops too
    # a joystick that stops publishing goes stale like a pose
    for _ in range(6):
        tick = step(bridge, tr, clock)
    assert tick.reasons == (safety.STALE_JOY,)


def test_estop_latches_until_rearmed():
    bridge, tr, clock = make_bridge(Push([1.0, 0.0]), Push([1.0, 0.0]))
    assert step(bridge, tr, clock).twists.any()
    tr.put_estop(True)
    assert step(bridge, tr, clock).reasons == (safety.ESTOP,)
    assert not bridge.rearm()  # still pressed
    tr.put_estop(False)
    tick = step(bridge, tr, clock)
    assert tick.reasons == (safety.ESTOP,) and not tick.twists.any()  # latched
    assert bridge.rearm()
    assert step(bridge, tr, clock).reasons == ()


def test_fence_stops_a_command_that_would_leave_and_allows_backing_in():
    # table at yaw 0 with its robot handle 2 mm inside the fence's right edge (x = 5.9)
    x = 5.9 - DEFAULT.handle_offset_m - 0.002
    out = make_bridge(Push([1.0, 0.0]), Push([1.0, 0.0]))
    back = make_bridge(Push([-1.0, 0.0]), Push([-1.0, 0.0]))
    ticks = [step(*out, pose=(x, 1.5, 0.0)) for _ in range(20)]
    fenced = [t for t in ticks if t.reasons == (safety.FENCE,)]
    assert fenced and all(not t.twists.any() for t in fenced)  # both bases zeroed
    # whatever went through keeps the robot base inside within its tick
    assert all(t.twists[0, 0] * DT <= 0.002 for t in ticks)
    moved = [step(*back, pose=(x, 1.5, 0.0)) for _ in range(20)]
    assert all(t.reasons == () for t in moved) and moved[-1].twists.any()


def test_leaving_the_fence_ends_the_episode_as_a_wall():
    bridge, tr, clock = make_bridge(Push([1.0, 0.0]), Push([1.0, 0.0]))
    step(bridge, tr, clock)
    tick = step(bridge, tr, clock, pose=(0.05, 0.2, 0.0))  # centre outside the fence
    assert tick.outcome == "wall" and not tick.twists.any()


def test_reaching_the_goal_ends_the_run(tmp_path):
    cal = calibration(goal_m=[3.9, 1.5], obstacles_m=[])
    bridge, tr, clock = make_bridge(Push([1.0, 0.0]), Push([1.0, 0.0]), cal=cal, out_dir=tmp_path)
    for _ in range(5):
        assert step(bridge, tr, clock).outcome is None
    tr.put_pose(3.5, 1.5, 0.0)  # the table's end now touches the goal's X
    path = bridge.run(duration_s=5.0)
    assert bridge.outcome == "success" and bridge.end_reason == "success"
    assert load_episode(path).outcome == "success"
    assert tr.last_sent("robot") == (0.0, 0.0) and tr.last_sent("human") == (0.0, 0.0)


def test_fallback_zeroes_the_twists_and_plans_are_recorded(tmp_path):
    planner = FallbackPlanner([1.0, 0.0], fallback_steps={0, 1, 2})
    bridge, tr, clock = make_bridge(planner, Push([1.0, 0.0]), out_dir=tmp_path)
    ticks = [step(bridge, tr, clock) for _ in range(6)]
    assert [t.reasons for t in ticks[:3]] == [(safety.FALLBACK,)] * 3
    assert all(t.reasons == () for t in ticks[3:]) and ticks[-1].twists.any()
    ep = load_episode(bridge.run(duration_s=0.0))
    assert ep.plans is not None and ep.plans.shape[0] == 6
    np.testing.assert_allclose(ep.actions[:3], 0.0)  # nothing applied while stopped
    assert ep.extra["robot"]["stop_reasons"] == [[0, 2, safety.FALLBACK]]
    assert ep.extra["robot"]["planner"] == {"fallback_frames": 3}


@pytest.mark.parametrize(
    ("error", "reason"), [(RuntimeError, "error"), (KeyboardInterrupt, "interrupt")]
)
def test_an_exception_or_ctrl_c_leaves_zero_twists_and_the_episode(tmp_path, error, reason):
    robot = Push([1.0, 0.0], fail_at=8, error=error)
    bridge, tr, clock = make_bridge(robot, Push([1.0, 0.0]), out_dir=tmp_path)
    tr.put_pose(3.0, 1.5, 0.0)
    clock.t = 1e9  # far ahead: the pose is fresh only if it is re-stamped each tick

    def fresh_pose():
        while True:
            tr.put_pose(3.0, 1.5, 0.0, stamp=clock.t)
            yield

    poses = fresh_pose()
    real_tick = bridge.tick

    def tick():
        next(poses)
        return real_tick()

    bridge.tick = tick
    with pytest.raises(error, match="partner failed"):
        bridge.run(duration_s=10.0)
    moving = [s for s in tr.sent if s[2] != 0.0]
    assert moving, "the bases were driven before the failure"
    assert tr.sent[-1][2:] == (0.0, 0.0) and tr.sent[-2][2:] == (0.0, 0.0)
    assert {tr.sent[-1][1], tr.sent[-2][1]} == {"robot", "human"}
    ep = load_episode(bridge.episode_path)
    assert ep.n_steps == 8 and ep.extra["robot"]["end_reason"] == reason


def test_a_sigterm_whose_interrupt_was_swallowed_still_ends_the_run():
    """The interrupt lands in whatever runs when SIGTERM comes; code with a bare ``except:``
    there (rospy's, during start-up) swallowed it once, and the twin ran on. The run still
    ends at its first tick, with zero twists, and the SIGTERM is forgotten once the outermost
    block is left."""
    if threading.current_thread() is not threading.main_thread():
        pytest.skip("Python runs signal handlers in the main thread only")
    bridge, tr, clock = make_bridge(Push([1.0, 0.0]), Push([1.0, 0.0]))
    tr.put_pose(3.0, 1.5, 0.0)
    with sigterm_interrupts():
        try:
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(5.0)  # the handler raises in here
        except KeyboardInterrupt:
            pass  # what a bare except: does
        else:
            pytest.fail("SIGTERM did not interrupt")
        with pytest.raises(KeyboardInterrupt):
            bridge.run(duration_s=10.0)
    assert bridge.end_reason == "interrupt"
    assert [s[1:] for s in tr.sent] == [("robot", 0.0, 0.0), ("human", 0.0, 0.0)]
    raise_if_terminated()  # forgotten: a later run in this process is not ended by it


def test_a_partner_spec_drives_the_bridge():
    robot = make_partner("follower?effort=full", "robot", np.random.default_rng(0))
    human = make_partner("sim-human", "human", np.random.default_rng(0))
    cal = calibration(goal_m=[5.0, 1.5], obstacles_m=[])
    bridge, tr, clock = make_bridge(robot, human, cal=cal)
    ticks = [step(bridge, tr, clock) for _ in range(30)]
    assert ticks[-1].reasons == () and ticks[-1].twists.any()
    assert bridge.scenario is not None
    np.testing.assert_allclose(bridge.scenario.goal, [1000.0, 300.0])


# -- the command line and ROS's absence -------------------------------------------------------


def test_robot_run_rejects_bad_input_before_touching_ros(tmp_path, capsys):
    bad = tmp_path / "cal.yaml"
    bad.write_text(yaml.safe_dump({**default_dict(), "watchdog_s": -1}))
    out = str(tmp_path / "out")
    assert main(["robot", "run", "--calibration", str(bad), "--out", out]) == 2
    assert "watchdog_s" in capsys.readouterr().err
    good = tmp_path / "good.yaml"
    good.write_text(yaml.safe_dump(default_dict()))  # no goal_m and no --map
    assert main(["robot", "run", "--calibration", str(good), "--out", out]) == 2
    assert "goal_m" in capsys.readouterr().err
    args = ["robot", "run", "--calibration", str(good), "--map", "unseen", "--out", out]
    assert main([*args, "--robot", "no-such-partner"]) == 2
    assert "no-such-partner" in capsys.readouterr().err


def run_python(code: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=False
    )


def test_missing_ros_is_a_one_line_error_naming_the_debian_packages():
    done = run_python(
        "import cocarry.robot.ros1 as r\n"
        "r.DEBIAN_DIST_PACKAGES = '/nonexistent'\n"
        "try:\n"
        "    r.import_ros()\n"
        "except r.RosError as exc:\n"
        "    print(exc)\n"
    )
    assert "python3-rospy" in done.stdout and "make system-deps" in done.stdout, done.stderr


def test_robot_run_without_a_master_exits_2_with_one_line(tmp_path):
    cal = tmp_path / "cal.yaml"
    cal.write_text(yaml.safe_dump({**default_dict(), "goal_m": GOAL_FAR}))
    with socket.socket() as s:  # a port nothing listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    done = subprocess.run(
        [
            sys.executable,
            "-m",
            "cocarry.ui.cli",
            "robot",
            "run",
            "--calibration",
            str(cal),
            "--out",
            str(tmp_path / "out"),
            "--ros-master",
            f"http://127.0.0.1:{port}/",
        ],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert done.returncode == 2, done.stderr
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and "no ROS master answers" in lines[0]


def test_the_vrnn_planner_holds_the_bases_until_it_has_a_plan():
    robot = make_partner("vrnn?n_candidates=8", "robot", np.random.default_rng(0))
    try:
        bridge, tr, clock = make_bridge(robot, Push([0.5, 0.0]))
        first = step(bridge, tr, clock)
        assert first.reasons == (safety.FALLBACK,) and not first.twists.any()
        deadline = time.monotonic() + 60.0
        tick = first
        while safety.FALLBACK in tick.reasons and time.monotonic() < deadline:
            time.sleep(DT)  # the planner plans on its own thread, in wall-clock time
            tick = step(bridge, tr, clock)
        assert tick.reasons == (), "the planner never delivered a plan"
        assert robot.last_plan is not None
    finally:
        robot.close()
