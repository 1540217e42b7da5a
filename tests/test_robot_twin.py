"""The MuJoCo twin's physics on its own (cocarry.robot.twin_physics): bases drive at their
commanded speed within the wheels' limit and turn the commanded way, the compliant grips keep the
table between the bases, the outcome checks, and determinism."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cocarry.robot.admittance import BASE_FACING_RAD
from cocarry.robot.calibration import load_calibration
from cocarry.robot.twin_physics import (
    TABLE_HEIGHT_M,
    BaseSpec,
    TwinPhysics,
    wheel_speeds,
)
from cocarry.sim.angles import wrap_to_pi
from cocarry.sim.scenario import Scenario

CAL = load_calibration()  # the packaged default: 200 px/m, planner (0, 0) at floor (0, 3)
# An open floor: the table starts at floor (1.5, 1.5) facing +x, the goal at (5, 1.5), one
# obstacle far up at (3, 2.5).
OPEN = Scenario(
    table_init=[300.0, 300.0, 0.0],
    goal=[1000.0, 300.0],
    obstacles=[[600.0, 100.0]],
    obstacle_sizes=[[50.0, 50.0]],
)


@pytest.fixture(scope="module")
def twin() -> TwinPhysics:
    return TwinPhysics(CAL, OPEN)


def drive_table(twin: TwinPhysics, speed: float) -> None:
    """Both bases drive the table along its axis (+x of the table) at ``speed`` m/s: a base
    facing the other way (``BASE_FACING_RAD``) reverses."""
    for base in ("robot", "human"):
        twin.set_twist(base, speed * math.cos(BASE_FACING_RAD[base]), 0.0)


def test_layout_on_the_floor(twin: TwinPhysics) -> None:
    twin.reset()
    np.testing.assert_allclose(twin.table_pose(), [1.5, 1.5, 0.0], atol=1e-9)
    poses = twin.base_poses()
    h = CAL.handle_offset_m
    np.testing.assert_allclose(poses["robot"][:2], [1.5 + h, 1.5], atol=1e-9)
    np.testing.assert_allclose(poses["human"][:2], [1.5 - h, 1.5], atol=1e-9)
    # each base faces along the table the way the bridge's admittance law assumes
    for base in ("robot", "human"):
        assert math.cos(poses[base][2] - BASE_FACING_RAD[base]) == pytest.approx(1.0)


def test_wheel_speeds_respect_the_limit_and_keep_the_curvature() -> None:
    spec = BaseSpec()
    left, right = wheel_speeds(0.35, 0.0, spec)
    assert left == right == pytest.approx(0.35 / spec.wheel_radius_m)
    left, right = wheel_speeds(3.0, 2.0, spec)
    assert max(abs(left), abs(right)) == pytest.approx(spec.max_wheel_speed)
    # the turn radius v / w = 1.5 m holds after the scaling
    v = (left + right) / 2 * spec.wheel_radius_m
    w = (right - left) * spec.wheel_radius_m / spec.wheel_separation_m
    assert v / w == pytest.approx(1.5)
    assert wheel_speeds(float("nan"), 0.0, spec) == (0.0, 0.0)


@pytest.mark.parametrize("speed", [0.2, 0.5])
def test_table_moves_at_the_commanded_speed(twin: TwinPhysics, speed: float) -> None:
    twin.reset()
    drive_table(twin, speed)
    twin.advance(1.0)  # the wheels' and the grips' transients
    start = twin.table_pose()
    twin.advance(2.0)
    travelled = twin.table_pose() - start
    assert travelled[0] / 2.0 == pytest.approx(speed, rel=0.03)
    assert abs(travelled[1]) < 0.01 and abs(travelled[2]) < 0.01
    assert twin.outcome() is None


def test_speed_is_capped_by_the_wheels(twin: TwinPhysics) -> None:
    twin.reset()
    drive_table(twin, 2.0)  # far over the Kobuki's 0.7 m/s
    twin.advance(1.0)
    start = twin.table_pose()[0]
    twin.advance(1.0)
    speed = twin.table_pose()[0] - start
    assert 0.65 < speed <= BaseSpec().max_speed_mps + 1e-3


def test_a_base_turns_the_commanded_way_and_the_grip_takes_it_up(twin: TwinPhysics) -> None:
    twin.reset()
    start = twin.base_poses()["human"][2]
    twin.set_twist("human", 0.0, 0.5)  # counter-clockwise, in place
    twin.advance(1.0)
    turned = wrap_to_pi(twin.base_poses()["human"][2] - start)
    assert turned == pytest.approx(0.5, rel=0.15)
    # the base turned under its grip: the yaw hinge is deflected the other way, the table stayed
    assert twin.grip_deflections()["human"][2] == pytest.approx(-turned, abs=0.05)
    np.testing.assert_allclose(twin.table_pose()[:2], [1.5, 1.5], atol=0.02)
    twin.set_twist("human", 0.0, -0.5)  # and back, clockwise
    twin.advance(1.0)
    assert abs(wrap_to_pi(twin.base_poses()["human"][2] - start)) < 0.1


def test_the_compliant_grips_keep_the_table_between_the_bases(twin: TwinPhysics) -> None:
    twin.reset()
    # the human end pushes along the table at 0.3 m/s, the robot's end gives way at only 0.2:
    # the grips are squeezed and the team settles between the two speeds
    drive_table(twin, 0.2)
    twin.set_twist("human", 0.3 * math.cos(BASE_FACING_RAD["human"]), 0.0)
    for _ in range(30):
        twin.advance(0.1)
        poses = twin.base_poses()
        mid = (poses["robot"][:2] + poses["human"][:2]) / 2
        x, y, _ = twin.table_pose()
        assert np.hypot(x - mid[0], y - mid[1]) < 0.05
        assert abs(y - 1.5) < 0.02
        height = twin.data.xpos[twin.model.body("table").id][2]
        assert height == pytest.approx(TABLE_HEIGHT_M, abs=0.02)
    start = twin.table_pose()[0]
    twin.advance(1.0)
    assert 0.2 < twin.table_pose()[0] - start < 0.3
    # squeezed: the bases are closer together than the handles, so each grip is pushed out
    # from its base along the table (+x for the robot's end, -x for the human's, table frame)
    yaw = twin.table_pose()[2]
    for base, outward in (("robot", 1.0), ("human", -1.0)):
        along = twin.grip_deflections()[base][0]  # along the base's own heading
        assert outward * along * math.cos(BASE_FACING_RAD[base]) > 0.005, base
    assert abs(yaw) < 0.02


def test_outcomes(twin: TwinPhysics) -> None:
    twin.reset()
    assert twin.outcome() is None and twin.inside_fence()
    goal = CAL.floor_layout(OPEN).goal
    twin.reset([goal[0], goal[1], 0.0])
    assert twin.outcome() == "success"
    # the robot's handle (and base) beyond the fence (x = 5.91 > 5.9 m), the table's footprint
    # still on the simulator's floor (x up to 5.9975 < 6 m)
    twin.reset([5.52, 0.5, 0.0])
    assert twin.table_outcome() is None
    assert not twin.inside_fence() and twin.outcome() == "wall"


def test_a_base_touching_an_obstacle_fails() -> None:
    # an obstacle just beyond the robot's end: its base (0.176 m radius, at 0.39 m) reaches
    # 0.566 m from the table centre, the table's footprint only 0.4775 m
    obstacle_x = 1.5 + 0.56 + 0.05  # floor m, its near side at 0.56 m from the centre
    scenario = Scenario(
        table_init=[300.0, 300.0, 0.0],
        goal=[1000.0, 300.0],
        obstacles=[[obstacle_x * 200.0, 300.0]],
        obstacle_sizes=[[20.0, 60.0]],
    )
    twin = TwinPhysics(CAL, scenario)
    assert twin.table_outcome() is None
    assert twin.touching_obstacles() == ["robot"]
    assert twin.outcome() == "obstacle"
    # the table itself meeting it counts by the simulator's geometry
    twin.reset([obstacle_x - 0.5, 1.5, 0.0])
    assert twin.table_outcome() == "obstacle"


def test_same_commands_same_result() -> None:
    def run() -> np.ndarray:
        twin = TwinPhysics(CAL, OPEN)
        trace = []
        for k in range(40):
            twin.set_twist("robot", -0.3 + 0.01 * k, 0.3 * math.sin(k / 5))
            twin.set_twist("human", 0.3, -0.2)
            twin.advance(1 / 30)
            trace.append(np.concatenate([twin.table_pose(), *twin.base_poses().values()]))
        return np.array(trace)

    np.testing.assert_array_equal(run(), run())


def test_offscreen_frame(twin: TwinPhysics) -> None:
    twin.reset()
    frame = twin.render(160, 120, camera="top")
    if frame is None:
        pytest.skip("no GL context for MuJoCo's offscreen renderer on this machine")
    assert frame.shape == (120, 160, 3) and frame.dtype == np.uint8
    assert frame.std() > 5  # not a blank image: the floor, fence, goal and robots show
