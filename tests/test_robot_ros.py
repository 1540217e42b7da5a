"""The robot bridge over real ROS 1 topics: a roscore on a free loopback port (the
``ros_master`` fixture), the bridge's Ros1Transport and the floor's side (Ros1Floor) in this
process, and ``cocarry robot run`` as a subprocess. No mocked ROS."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import yaml

from _ros_helpers import constant_push, wait_until
from cocarry.data.episode import load_episode
from cocarry.robot import safety
from cocarry.robot.bridge import Bridge
from cocarry.robot.calibration import load_calibration, parse_calibration
from cocarry.robot.ros1 import Ros1Floor, Ros1Transport

TESTS = Path(__file__).parent
pytestmark = pytest.mark.filterwarnings("ignore:notifyAll:DeprecationWarning")  # rospy's own


def floor_calibration(tmp_path: Path | None = None):
    """The default calibration with a goal far from the table (nothing ends by itself); also
    written to ``tmp_path/cal.yaml`` when given."""
    data = {**load_calibration().to_dict(), "goal_m": [5.8, 2.8], "obstacles_m": []}
    if tmp_path is not None:
        (tmp_path / "cal.yaml").write_text(yaml.safe_dump(data))
    return parse_calibration(data, "floor")


class PosePublisher:
    """Publishes the table's (still) pose at ``hz`` on a thread until :meth:`stop`."""

    def __init__(self, floor: Ros1Floor, hz: float = 60.0) -> None:
        self.floor, self.period = floor, 1.0 / hz
        self.last_stamp = 0.0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            self.last_stamp = self.floor.now()
            self.floor.publish_pose(3.0, 1.5, 0.0, stamp=self.last_stamp)
            time.sleep(self.period)

    def stop(self) -> None:
        self._stop.set()
        self._thread.join()


def moving(twists) -> bool:
    return any(lin != 0.0 for _, lin, _ in twists)


def test_bridge_publishes_twists_while_poses_arrive_and_stops_when_they_stop(ros_master):
    cal = floor_calibration()
    floor, transport = Ros1Floor(cal), Ros1Transport(cal)
    bridge = Bridge(cal, transport, constant_push("robot", None), constant_push("human", None))
    runner = threading.Thread(target=bridge.run, kwargs={"duration_s": 30.0}, daemon=True)
    poses: PosePublisher | None = None
    try:
        wait_until(floor.connected, 10.0, "the bridge's and the floor's topics to connect")
        poses = PosePublisher(floor)
        runner.start()
        wait_until(
            lambda: moving(floor.twists["robot"]) and moving(floor.twists["human"]),
            10.0,
            "both bases to be driven",
        )  # each base's twists arrive on their own topic, in either order
        poses.stop()
        stopped_after = len(floor.twists["robot"])
        wait_until(
            lambda: (
                bridge.last_tick is not None and bridge.last_tick.reasons == (safety.STALE_POSE,)
            ),
            5.0,
            "the watchdog to stop the bases",
        )
        time.sleep(0.3)  # a few more ticks on the wire
        after = floor.twists["robot"][stopped_after:]
        first_zero = next(i for i, (_, lin, _) in enumerate(after) if lin == 0.0)
        assert all(lin == 0.0 and ang == 0.0 for _, lin, ang in after[first_zero:])
        assert floor.last_twist("human") == (0.0, 0.0)
    finally:
        if poses is not None:
            poses.stop()
        bridge.request_stop()
        if runner.is_alive():
            runner.join(timeout=5.0)
        transport.close()
        floor.close()


def test_sigint_to_cocarry_robot_run_leaves_a_zero_twist_last(ros_master, tmp_path):
    cal = floor_calibration(tmp_path)
    floor = Ros1Floor(cal)
    env = {
        **os.environ,
        "PYTHONPATH": os.pathsep.join([str(TESTS), os.environ.get("PYTHONPATH", "")]),
    }
    cmd = [
        sys.executable,
        "-m",
        "cocarry.ui.cli",
        "robot",
        "run",
        "--calibration",
        str(tmp_path / "cal.yaml"),
        "--robot",
        "_ros_helpers:constant_push?fx=1.0",
        "--human",
        "_ros_helpers:constant_push?fx=1.0",
        "--out",
        str(tmp_path / "out"),
        "--ros-master",
        ros_master,
    ]
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    poses = PosePublisher(floor)
    try:
        wait_until(
            lambda: (
                moving(floor.twists["robot"])
                and moving(floor.twists["human"])
                or proc.poll() is not None
            ),
            60.0,
            "`cocarry robot run` to drive both bases",
        )
        assert proc.poll() is None, proc.communicate()[1].decode()
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=30)
    finally:
        poses.stop()
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    time.sleep(0.3)  # anything still in flight arrives
    try:
        assert proc.returncode == 130, err.decode()
        for base in ("robot", "human"):
            assert floor.last_twist(base) == (0.0, 0.0), floor.twists[base][-5:]
        (episode,) = (tmp_path / "out").glob("*.npz")
        ep = load_episode(episode)
        assert ep.extra["robot"]["end_reason"] == "interrupt" and ep.n_steps > 0
    finally:
        floor.close()
