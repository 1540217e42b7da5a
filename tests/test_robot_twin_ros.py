"""The bridge against the MuJoCo twin over real ROS 1 (a roscore on a free loopback port, the
``ros_master`` fixture): a planner and a simulated person carry the table to the goal, a stale
pose stops the bases within the watchdog time, the fence and the e-stop hold, and Ctrl+C to a
running bridge leaves zero twists on the wire. No mocked ROS: the twin publishes motion
capture and reads the bases' twists on the calibration's topics, as the floor would."""

from __future__ import annotations

import dataclasses
import os
import signal
import threading

import numpy as np
import pytest

from _ros_helpers import constant_push, wait_until
from cocarry.data.episode import load_episode
from cocarry.partners.protocol import close_partners, make_partner
from cocarry.robot.bridge import Bridge
from cocarry.robot.calibration import load_calibration
from cocarry.robot.ros1 import Ros1Transport
from cocarry.robot.twin_eval import TwinSettings, run_twin_episode
from cocarry.robot.twin_node import TwinNode
from cocarry.robot.twin_physics import TwinPhysics
from cocarry.sim.scenario import Scenario

pytestmark = pytest.mark.filterwarnings("ignore:notifyAll:DeprecationWarning")  # rospy's own

CAL = load_calibration()  # 200 px/m, planner (0, 0) at floor (0, 3)
# Floor (1.5, 1.5) to (4, 1.5): the robot's end (planner theta = pi) trails, the person leads.
STRAIGHT = Scenario(
    table_init=[300.0, 300.0, np.pi], goal=[800.0, 300.0], obstacles=[], obstacle_sizes=[]
)
# No goal within reach: the table starts at floor (2.5, 1.5), the goal is far behind it.
OPEN = Scenario(table_init=[500.0, 300.0, 0.0], goal=[80.0, 80.0], obstacles=[], obstacle_sizes=[])


def after(twists: list[tuple[float, float, float]], t: float) -> list[tuple[float, float]]:
    """The (linear, angular) twists that arrived after ROS time ``t``."""
    return [(lin, ang) for arrival, lin, ang in twists if arrival > t]


def moving(twists: list[tuple[float, float]]) -> bool:
    return any(lin != 0.0 or ang != 0.0 for lin, ang in twists)


def at_rest(node: TwinNode) -> bool:
    return all(abs(v) < 0.02 and abs(w) < 0.05 for v, w in node.twin.base_twists().values())


def at(delay_s: float, action) -> threading.Timer:
    timer = threading.Timer(delay_s, action)
    timer.daemon = True
    timer.start()
    return timer


@pytest.mark.slow
def test_a_planner_and_a_simulated_person_carry_the_twin_to_the_goal(ros_master, tmp_path):
    rng = np.random.default_rng(0)
    robot, human = make_partner("vrnn", "robot", rng), make_partner("sim-human", "human", rng)
    try:
        result = run_twin_episode(
            CAL,
            STRAIGHT,
            robot,
            human,
            names=("vrnn", "sim-human"),
            out_dir=tmp_path,
            settings=TwinSettings(max_s=25.0),
        )
    finally:
        close_partners(robot, human)
    assert result.outcome == "success" and result.end_reason == "success"
    episode = load_episode(result.episode_path)
    assert episode.outcome == "success" and episode.source == "robot"
    # the bridge's record is the twin's motion capture, in planner coordinates
    final = CAL.pose_to_planner(result.trajectory[-1, 1:4])
    assert np.hypot(*(final[:2] - STRAIGHT.goal)) < 150.0
    assert np.hypot(*(episode.states[-1, :2] - final[:2])) < 20.0
    # the grips carried the table: their springs felt the carry, within the arm's reach
    assert 0.0 < np.abs(result.grip_forces[:, 1:]).max() < 300.0 * 0.1 + 1e-6


def test_a_stale_pose_stops_both_bases_within_the_watchdog(ros_master, tmp_path):
    paused: dict[str, float] = {}
    keep: dict[str, TwinNode] = {}

    def pause(node: TwinNode) -> None:
        node.pause_publishing()  # motion capture drops out; the physics goes on
        paused["t"] = node.floor.now()

    def ready(node: TwinNode, bridge) -> None:
        keep["node"] = node
        at(1.5, lambda: pause(node))

    run_twin_episode(
        CAL,
        OPEN,
        constant_push("robot", None, fx=0.6),
        constant_push("human", None, fx=0.6),
        names=("push", "push"),
        out_dir=tmp_path,
        settings=TwinSettings(max_s=3.0),
        node_ready=ready,
    )
    node = keep["node"]
    t = paused["t"]
    twists = node.floor.twists
    assert moving(after(twists["robot"], 0.0)) and moving(after(twists["human"], 0.0))
    # the last pose was captured by t; the watchdog (0.1 s) and one 30 Hz tick later every
    # twist on the wire is zero
    deadline = t + CAL.watchdog_s + 2.0 / 30.0
    for base in ("robot", "human"):
        assert moving([(lin, ang) for arrival, lin, ang in twists[base] if arrival <= t])
        assert not moving(after(twists[base], deadline))
        assert after(twists[base], deadline), "the bridge kept publishing its zero twists"
    assert at_rest(node)
    assert node.outcome is None  # nothing was hit while motion capture was out


def test_the_fence_holds(ros_master, tmp_path):
    # a fence 0.3 m ahead of the robot's base: both ends push the table straight at it, at the
    # speed of a team closing in on an edge (0.1 m/s)
    fence = ((0.1, 0.1), (3.2, 2.9))
    cal = dataclasses.replace(CAL, fence_m=fence)
    keep: dict[str, TwinNode] = {}
    result = run_twin_episode(
        cal,
        OPEN,
        constant_push("robot", None, fx=0.4),
        constant_push("human", None, fx=0.4),
        names=("push", "push"),
        out_dir=tmp_path,
        settings=TwinSettings(max_s=6.0),
        node_ready=lambda node, bridge: keep.setdefault("node", node),
    )
    node = keep["node"]
    handle_x = cal.handles_m(result.trajectory[:, 1:4])[:, 0, 0]  # the robot's handle
    base_x = np.array(node.base_trajectory)[:, 1]
    assert handle_x.max() > fence[1][0] - 0.05  # it came up to the fence
    # and stopped before it: the bridge looks ahead by a tick, the pose's possible age and the
    # braking distance, so the handle never crosses the line; the base, which leads its handle
    # by what the sprung grip gives while it pulls the table, stays within that give
    assert handle_x.max() < fence[1][0]
    assert base_x.max() < fence[1][0] + 0.01
    assert result.outcome is None
    assert node.floor.last_twist("robot") == (0.0, 0.0) == node.floor.last_twist("human")
    # the bridge's fence rule stopped them
    extra = load_episode(result.episode_path).extra["robot"]
    assert any("fence" in label for _, _, label in extra["stop_reasons"])


def test_the_estop_holds_until_rearmed(ros_master, tmp_path):
    times: dict[str, float] = {}
    keep: dict[str, TwinNode] = {}

    def press(node: TwinNode) -> None:
        node.floor.publish_estop(True)
        times["pressed"] = node.floor.now()

    def release(node: TwinNode) -> None:
        node.floor.publish_estop(False)  # released, but nobody re-arms the bridge
        times["released"] = node.floor.now()

    def ready(node: TwinNode, bridge) -> None:
        keep["node"] = node
        at(1.0, lambda: press(node))
        at(2.0, lambda: release(node))

    run_twin_episode(  # the twin's latched e-stop publisher goes with it (no stop left over)
        CAL,
        OPEN,
        constant_push("robot", None, fx=0.6),
        constant_push("human", None, fx=0.6),
        names=("push", "push"),
        out_dir=tmp_path,
        settings=TwinSettings(max_s=3.5),
        node_ready=ready,
    )
    node = keep["node"]
    twists = node.floor.twists
    for base in ("robot", "human"):
        before = [(lin, ang) for arrival, lin, ang in twists[base] if arrival <= times["pressed"]]
        assert moving(before)
        # stopped from a tick after the press, and still stopped after the release
        assert not moving(after(twists[base], times["pressed"] + 2.0 / 30.0))
        assert after(twists[base], times["released"] + 0.5)
    assert at_rest(node)


def test_ctrl_c_to_the_bridge_leaves_zero_twists_on_the_wire(ros_master):
    # SIGINT to this process while the bridge runs in its main thread, as Ctrl+C in a terminal
    # running it would (`cocarry robot run` is the same Bridge.run; tests/test_robot_ros.py
    # sends the signal to that command itself)
    twin = TwinPhysics(CAL, OPEN)
    node = TwinNode(twin)
    transport = Ros1Transport(CAL)
    push = constant_push("robot", None, fx=0.6)
    bridge = Bridge(CAL, transport, push, constant_push("human", None, fx=0.6), scenario=OPEN)
    try:
        wait_until(node.connected, 10.0, "the bridge and the twin to connect")
        node.start()
        at(1.5, lambda: os.kill(os.getpid(), signal.SIGINT))
        with pytest.raises(KeyboardInterrupt):
            bridge.run(duration_s=20.0)
        assert bridge.end_reason == "interrupt"
        wait_until(lambda: at_rest(node), 5.0, "the twin's bases to come to rest")
    finally:
        node.stop()
        transport.close()
        twin.close()
    for base in ("robot", "human"):
        received = node.floor.twists[base]
        assert moving([(lin, ang) for _, lin, ang in received])  # they were driven
        assert received[-1][1:] == (0.0, 0.0)  # and the last word on the wire was zero
    assert node.outcome is None
