"""SIGTERM to ``cocarry twin`` ends the run as Ctrl+C does (exit 130) and stops the private
roscore it started, the ROS master itself included.

roslaunch starts each of its nodes (rosmaster, rosout) in a session of its own, so the test
watches the processes, not a process group: it finds the roscore tree among the command's
descendants in ``/proc`` and checks each of those pids (with its start time, so that a reused
pid does not count) until none runs. A zombie has exited and waits only to be reaped by its
new parent (in a container, PID 1 may never do that), so it counts as gone."""

from __future__ import annotations

import os
import re
import shutil
import signal
import subprocess
import sys
import time
import xmlrpc.client
from pathlib import Path

import pytest

# the product's own /proc readers: the test checks what ros_master does with them, not them
from cocarry.robot.twin_eval import _proc_stat, _running, _signal_node

ROOT = Path(__file__).resolve().parents[1]
ROS_COMMANDS = ("roscore", "rosmaster", "rosout")


def _cmdline(pid: int) -> list[str]:
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as f:
            return f.read().decode(errors="replace").split("\0")
    except OSError:
        return []


def _descendants(root: int) -> dict[int, int]:
    """pid -> start time of every process whose chain of parents leads to ``root``."""
    parents: dict[int, tuple[int, int]] = {}
    for entry in os.listdir("/proc"):
        if entry.isdigit() and (stat := _proc_stat(int(entry))) is not None:
            parents[int(entry)] = (stat[1], stat[2])
    found = {}
    for pid, (ppid, started) in parents.items():
        seen = set()
        while ppid not in seen and ppid > 1:
            if ppid == root:
                found[pid] = started
                break
            seen.add(ppid)
            ppid = parents.get(ppid, (0, 0))[0]
    return found


def _ros_processes(root: int) -> dict[int, tuple[int, str]]:
    """pid -> (start time, command) of the roscore tree's processes under ``root``."""
    found = {}
    for pid, started in _descendants(root).items():
        # the program (or the script a Python runs); the arguments name the ROS home, whose
        # temporary directory is called cocarry-roscore-*
        names = [os.path.basename(word) for word in _cmdline(pid)[:2]]
        name = next((n for n in names if n in ROS_COMMANDS), None)
        if name is not None:
            found[pid] = (started, name)
    return found


def _same_home(home: str) -> dict[int, tuple[int, str]]:
    """pid -> (start time, command) of every ROS process whose log lies under ``home``, the
    private roscore's ROS home (its nodes get ``__log:=HOME/log/...``): found whatever their
    parent now is."""
    found = {}
    for entry in os.listdir("/proc"):
        if entry.isdigit() and (stat := _proc_stat(int(entry))) is not None:
            words = _cmdline(int(entry))
            names = [os.path.basename(word) for word in words[:2]]
            name = next((n for n in names if n in ROS_COMMANDS), None)
            if name is not None and any(w.startswith(f"__log:={home}/") for w in words):
                found[int(entry)] = (stat[2], name)
    return found


def _ros_home(pid: int) -> str | None:
    """The ROS home of a node ``pid`` (``__log:=HOME/log/RUN/NAME.log``)."""
    for word in _cmdline(pid):
        if word.startswith("__log:=") and "/log/" in word:
            return word[len("__log:=") :].rsplit("/log/", 1)[0]
    return None


def _master_answers(pid: int) -> bool:
    """Whether the rosmaster ``pid`` answers on the port of its command line."""
    words = _cmdline(pid)
    port = next((words[i + 1] for i, w in enumerate(words[:-1]) if w == "-p"), None)
    if port is None or not re.fullmatch(r"\d+", port):
        return False
    try:
        answer = xmlrpc.client.ServerProxy(f"http://127.0.0.1:{port}/").getPid("/test_probe")
    except (OSError, xmlrpc.client.Error):
        return False
    return answer[0] == 1 and int(answer[2]) == pid


def _wait(condition, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.05)
    return True


@pytest.mark.slow
def test_sigterm_to_cocarry_twin_exits_130_and_stops_its_rosmaster(tmp_path):
    if shutil.which("roscore") is None:
        pytest.skip("roscore is not installed (Debian package ros-core; `make system-deps`)")
    env = {k: v for k, v in os.environ.items() if not k.startswith("ROS_")}
    env["PYTHONPATH"] = str(ROOT / "src") + os.pathsep + env.get("PYTHONPATH", "")
    env["PYTHONFAULTHANDLER"] = "1"  # SIGABRT then prints every thread's stack (below)
    stderr = tmp_path / "twin.stderr"
    with open(stderr, "wb") as err:
        proc = subprocess.Popen(
            [sys.executable, "-m", "cocarry.ui.cli", "twin", "--robot", "idle", "--human"]
            + ["idle", "--maps", "unseen", "--episodes", "1", "--max-steps", "3000"]
            + ["--json", str(tmp_path / "twin.json"), "--out", str(tmp_path / "out")],
            env=env,
            stdout=subprocess.DEVNULL,
            stderr=err,
        )
    ros: dict[int, tuple[int, str]] = {}
    home: str | None = None
    try:

        def master_up() -> bool:
            ros.update(_ros_processes(proc.pid))
            masters = [pid for pid, (_, name) in ros.items() if name == "rosmaster"]
            return proc.poll() is not None or any(_master_answers(pid) for pid in masters)

        started = _wait(master_up, 120.0)
        why = stderr.read_text(errors="replace")[-2000:]
        assert proc.poll() is None, f"cocarry twin ended before its master was up:\n{why}"
        assert started, f"no rosmaster under cocarry twin answered within 120 s:\n{why}"
        ros.update(_ros_processes(proc.pid))
        master = next(pid for pid, (_, name) in ros.items() if name == "rosmaster")
        home = _ros_home(master)

        proc.send_signal(signal.SIGTERM)
        try:
            rc = proc.wait(timeout=60)
        except subprocess.TimeoutExpired:
            proc.send_signal(signal.SIGABRT)  # where it hangs: each thread's stack on stderr
            proc.wait(timeout=30)
            why = stderr.read_text(errors="replace")[-6000:]
            pytest.fail(f"cocarry twin still ran 60 s after SIGTERM:\n{why}")
        assert rc == 130, stderr.read_text(errors="replace")[-2000:]
        assert _wait(lambda: not _running(master, ros[master][0]), 30.0), (
            f"the rosmaster (pid {master}) still runs 30 s after cocarry twin exited"
        )

        def still() -> dict[str, int]:
            if home is not None:  # nodes started since, reparented once roscore is gone
                ros.update(_same_home(home))
            return {name: pid for pid, (t, name) in ros.items() if _running(pid, t)}

        assert _wait(lambda: not still(), 10.0), f"the roscore's processes outlived it: {still()}"
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        # leave nothing behind, whatever the outcome: what roscore started since, too
        for pid, (t, _) in list(ros.items()):
            if _running(pid, t):
                ros.update(_ros_processes(pid))
        if home is not None:
            ros.update(_same_home(home))
        for pid, (t, _) in ros.items():
            if _running(pid, t):
                _signal_node(pid, signal.SIGKILL)
