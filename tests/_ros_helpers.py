"""A real ROS 1 master for tests: the session fixture ``ros_master``.

It is the master ``cocarry twin`` starts for itself (:func:`cocarry.robot.twin_eval.ros_master`):
``roscore -p PORT`` on a free loopback port, in its own process group with its logs and ROS home
in a temporary directory, with this process's ROS environment pointed at it (child processes
inherit it), stopped at the end of the session. Tests that use it are skipped, naming the
reason, only when ``roscore`` is not installed.

One master per test session: rospy allows one node per process, on one master. The fixture is
registered once, in ``tests/conftest.py``, so every module that asks for ``ros_master`` shares
that one master (a fixture imported into two modules would start two, and a node made in the
first would stay on the first).
"""

from __future__ import annotations

import shutil
import time
from collections.abc import Callable, Iterator

import numpy as np
import pytest

from cocarry.robot.twin_eval import ros_master


def wait_until(condition: Callable[[], bool], timeout_s: float, what: str) -> None:
    """Poll ``condition`` every 20 ms; fail the test naming ``what`` after ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            pytest.fail(f"timed out after {timeout_s} s waiting for {what}")
        time.sleep(0.02)


@pytest.fixture(scope="session", name="ros_master")
def ros_master_fixture() -> Iterator[str]:
    """The URI of a running ROS master: the private master ``cocarry twin`` starts
    (:func:`cocarry.robot.twin_eval.ros_master`), for the whole session (module docstring)."""
    if shutil.which("roscore") is None:
        pytest.skip("roscore is not installed (Debian package ros-core; `make system-deps`)")
    with ros_master() as uri:
        yield uri


class ConstantPush:
    """A partner that pushes its end with one constant force (world frame, [-1, 1])."""

    def __init__(self, force: tuple[float, float]) -> None:
        self.force = np.asarray(force, dtype=np.float64)

    def reset(self, scenario: dict) -> None:
        pass

    def act(self, obs: dict) -> np.ndarray:
        return self.force.copy()


def constant_push(role: str, rng: object, fx: float = 1.0, fy: float = 0.0) -> ConstantPush:
    """Partner factory ``_ros_helpers:constant_push?fx=..&fy=..`` (a ``cocarry robot run``
    subprocess finds it with ``tests/`` on ``PYTHONPATH``)."""
    return ConstantPush((fx, fy))
