"""Partners on the physics twin, over real ROS 1: the episodes behind ``cocarry twin``.

Per scenario, :func:`run_twin_episode`:

1. builds the twin of the scenario on the floor (:class:`~cocarry.robot.twin_physics.
   TwinPhysics`, laid out by the calibration) and starts it as a ROS participant
   (:class:`~cocarry.robot.twin_node.TwinNode`: motion capture out, the bases' twists in);
2. starts the bridge (:class:`~cocarry.robot.bridge.Bridge` on a
   :class:`~cocarry.robot.ros1.Ros1Transport`) with the robot partner at the robot end and the
   human partner at the human end (the bridge's partner input for the human end: the person's
   force enters the same admittance law and safety layer a joystick's would);
3. waits until the two see each other on the topics, then runs the bridge in real time until
   the episode ends or ``max_s`` passes. The twin's own outcome is the floor's truth: once the
   twin has one, the bridge gets :data:`END_GRACE_TICKS` ticks to see it in the poses itself,
   and is then stopped (:meth:`Bridge.request_stop`), as an experimenter would stop a run whose
   base has hit an obstacle, which motion capture of the table cannot show;
4. the bridge writes the episode (a cocarry Episode, ``source`` "robot") to ``out_dir``; its
   outcome is the bridge's view ("timeout" for a run stopped from outside).

:func:`run_twin_eval` does this for every scenario on one ROS master and summarises the
episodes as ``cocarry eval teams`` does (:func:`cocarry.eval.episode_metrics.aggregate`), adding
per episode the bridge's own outcome beside the twin's, the grips' measured spring force (N) and
the bridge's command latency. Partner seeds follow :mod:`cocarry.eval.sweep`: episode ``i``
draws its robot's and human's generators from ``SeedSequence(seed, spawn_key=(i,))``, so the
same seed meets the same simulated people as a sweep in the simulator (the twin runs in
wall-clock time, so its episodes are not bit-for-bit repeatable; the physics alone is).

:func:`ros_master` starts a private ``roscore`` when no master is given.
"""

from __future__ import annotations

import functools
import json
import os
import shutil
import signal
import socket
import subprocess
import tempfile
import threading
import time
import xmlrpc.client
from collections.abc import Callable, Iterator, Sequence
from contextlib import ExitStack, contextmanager
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image

from cocarry.data.episode import load_episode
from cocarry.eval.episode_metrics import aggregate, episode_summary
from cocarry.io.atomic import atomic_write, atomic_write_text
from cocarry.partners.protocol import Partner, close_partners, make_partner
from cocarry.robot.bridge import (
    DEFAULT_RATE_HZ,
    Bridge,
    raise_if_terminated,
    sigterm_interrupts,
)
from cocarry.robot.calibration import Calibration
from cocarry.robot.ros1 import DEBIAN_PACKAGES, Ros1Transport, RosError
from cocarry.robot.twin_node import DEFAULT_RATE_HZ as MOCAP_RATE_HZ
from cocarry.robot.twin_node import TwinNode
from cocarry.robot.twin_physics import GL_BACKEND, TwinPhysics
from cocarry.sim.render import render_episode_gif, write_gif
from cocarry.sim.scenario import Scenario
from cocarry.sim.table_carry import MAX_STEPS

MASTER_START_TIMEOUT_S = 30.0
ROSCORE_STOP_TIMEOUT_S = 10.0  # SIGINT to SIGKILL for roslaunch
ROSCORE_LINGER_S = 1.0  # how long a roslaunch whose nodes are gone may take to exit
NODE_STOP_TIMEOUT_S = 5.0  # per signal, for a node that outlived roslaunch
GIF_FPS = 10.0  # frames kept per second of an episode for its GIF
FRAME_SIZE = (640, 360)  # width, height of the offscreen frames
END_GRACE_TICKS = 2  # bridge ticks it has to see the twin's outcome itself before being stopped


@dataclass(frozen=True)
class TwinSettings:
    """How the twin and the bridge run (defaults in brackets, and why).

    Attributes:
        mocap_rate_hz: motion-capture rate [120: a common OptiTrack / Vicon setting].
        latency_s: motion capture's delay from capture to publication [0: add a real one].
        noise_m: std of the pose's x and y noise [0: the ideal floor].
        noise_rad: std of its yaw noise [0].
        bridge_rate_hz: the bridge's control rate [30: the planner's frame rate].
        max_s: the longest episode [1000 frames at 30 Hz, as ``cocarry eval teams``].
        connect_timeout_s: how long the bridge and the twin may take to find each other [10].
    """

    mocap_rate_hz: float = MOCAP_RATE_HZ
    latency_s: float = 0.0
    noise_m: float = 0.0
    noise_rad: float = 0.0
    bridge_rate_hz: float = DEFAULT_RATE_HZ
    max_s: float = MAX_STEPS / DEFAULT_RATE_HZ
    connect_timeout_s: float = 10.0


@dataclass
class TwinEpisode:
    """One episode on the twin: the bridge's ``episode_path`` (None when no step ran), the
    twin's ``outcome`` and its physics time ``outcome_s`` (None while it had none), why the
    bridge's run ended (``end_reason``), the bridge's per-tick command latencies (ms), the
    table's published floor trajectory (rows t, x, y, yaw), the grips' spring forces (rows t,
    robot along, lateral, human along, lateral; N) and the offscreen frames drawn (None
    entries where no GL context could be made)."""

    episode_path: Path | None
    outcome: str | None
    outcome_s: float | None
    end_reason: str | None
    latencies_ms: list[float]
    trajectory: np.ndarray
    grip_forces: np.ndarray
    frames: list[Any] = field(default_factory=list)


# -- the ROS master -----------------------------------------------------------------------


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _master_pid(uri: str) -> int | None:
    """The pid of the ROS master answering at ``uri``, None while none answers."""
    try:
        answer: Any = xmlrpc.client.ServerProxy(uri).getPid("/cocarry_probe")
    except (OSError, xmlrpc.client.Error):
        return None
    return int(answer[2]) if answer[0] == 1 else None


def _proc_stat(pid: int) -> tuple[str, int, int] | None:
    """State, parent pid and start time (clock ticks after boot) of process ``pid`` from
    ``/proc``; None when there is no such process."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
    except (OSError, IndexError):
        return None
    return fields[0], int(fields[1]), int(fields[19])


def _children(pid: int) -> dict[int, int]:
    """The processes whose parent is ``pid``: pid -> start time."""
    kids = {}
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            stat = _proc_stat(int(entry))
            if stat is not None and stat[1] == pid:
                kids[int(entry)] = stat[2]
    return kids


def _running(pid: int, started: int) -> bool:
    """Whether process ``pid`` that started at ``started`` still runs: an exited process
    waiting to be reaped (zombie) does not, nor a later process that reuses the pid."""
    stat = _proc_stat(pid)
    return stat is not None and stat[2] == started and stat[0] not in ("Z", "X")


def _signal_node(pid: int, sig: int) -> None:
    """``sig`` to a node's process group where it leads one (roslaunch starts each node with
    ``setsid``), else to the process."""
    try:
        if os.getpgid(pid) == pid:
            os.killpg(pid, sig)
        else:
            os.kill(pid, sig)
    except ProcessLookupError:
        pass


def _stop_roscore(proc: subprocess.Popen[bytes], nodes: dict[int, int]) -> None:
    """Stop a private roscore and every node it started (``nodes``, pid -> start time, the
    master's among them once it answered; its children are added as they are seen).

    roslaunch starts each node (rosmaster, rosout) in a session of its own, so signalling the
    roscore's process group reaches roslaunch only: it stops its nodes itself on SIGINT, but
    a roslaunch killed before it has (SIGKILL after :data:`ROSCORE_STOP_TIMEOUT_S`) would
    leave them running, reparented away from this process. So the nodes are watched here and
    stopped directly (SIGINT, then SIGKILL) if they outlive roslaunch, and this returns only
    once they no longer run. A roslaunch whose nodes are all gone gets
    :data:`ROSCORE_LINGER_S` to exit before it is killed (one interrupted while waiting for its
    master to come up waits out its own 10 s start-up timeout otherwise)."""
    nodes.update(_children(proc.pid))
    try:
        os.killpg(proc.pid, signal.SIGINT)
    except ProcessLookupError:
        pass
    deadline = time.monotonic() + ROSCORE_STOP_TIMEOUT_S
    nodes_gone_at: float | None = None
    while proc.poll() is None:
        nodes.update(_children(proc.pid))
        now = time.monotonic()
        if any(_running(pid, started) for pid, started in nodes.items()):
            nodes_gone_at = None
        elif nodes_gone_at is None:
            nodes_gone_at = now
        if now > deadline or (nodes_gone_at is not None and now > nodes_gone_at + ROSCORE_LINGER_S):
            break
        time.sleep(0.05)
    if proc.poll() is None:
        nodes.update(_children(proc.pid))  # the last look: a killed roslaunch starts no more
        try:
            os.killpg(proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        proc.wait()
    for sig, wait_s in (
        (signal.SIGINT, NODE_STOP_TIMEOUT_S),
        (signal.SIGKILL, NODE_STOP_TIMEOUT_S),
    ):
        left = [pid for pid, started in nodes.items() if _running(pid, started)]
        if not left:
            return
        for pid in left:
            _signal_node(pid, sig)
        deadline = time.monotonic() + wait_s
        while time.monotonic() < deadline and any(_running(pid, nodes[pid]) for pid in left):
            time.sleep(0.05)


@contextmanager
def ros_master(uri: str | None = None) -> Iterator[str]:
    """The ROS master to use: ``uri`` as given, or a private ``roscore -p PORT`` on a free
    loopback port (its own session, logs and ROS home in a temporary directory;
    ``ROS_MASTER_URI`` and ``ROS_HOSTNAME=127.0.0.1`` are set for this process while it runs,
    then restored). On the way out the roscore and the nodes it started, the master
    included, are stopped before this returns (:func:`_stop_roscore`).
    :class:`~cocarry.robot.ros1.RosError` when roscore is missing or does not start."""
    if uri is not None:
        yield uri
        return
    roscore = shutil.which("roscore")
    if roscore is None:
        raise RosError(f"roscore is not installed: install the Debian packages {DEBIAN_PACKAGES}")
    home = Path(tempfile.mkdtemp(prefix="cocarry-roscore-"))
    port = _free_port()
    own = f"http://127.0.0.1:{port}/"
    env = {
        "ROS_MASTER_URI": own,
        "ROS_HOSTNAME": "127.0.0.1",
        "ROS_HOME": str(home),
        "ROS_LOG_DIR": str(home / "log"),
    }
    saved = {key: os.environ.get(key) for key in env}
    nodes: dict[int, int] = {}
    with open(home / "roscore.log", "wb") as log:
        proc = subprocess.Popen(
            [roscore, "-p", str(port)],
            env={**os.environ, **env},
            stdout=log,
            stderr=subprocess.STDOUT,
            start_new_session=True,
        )
        try:
            deadline = time.monotonic() + MASTER_START_TIMEOUT_S
            while (master := _master_pid(own)) is None:
                if proc.poll() is not None or time.monotonic() > deadline:
                    log.flush()
                    tail = (home / "roscore.log").read_text(errors="replace")[-300:]
                    raise RosError(f"roscore -p {port} did not start: {' '.join(tail.split())}")
                time.sleep(0.05)
            stat = _proc_stat(master)
            if stat is not None:
                nodes[master] = stat[2]
            os.environ.update(env)
            yield own
        finally:
            _stop_roscore(proc, nodes)
            for key, value in saved.items():
                if value is None:
                    os.environ.pop(key, None)
                else:
                    os.environ[key] = value
            shutil.rmtree(home, ignore_errors=True)


# -- one episode --------------------------------------------------------------------------


def _wait_for(condition: Callable[[], bool], timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        raise_if_terminated()
        if time.monotonic() > deadline:
            raise RosError(f"timed out after {timeout_s:g} s waiting for {what}")
        time.sleep(0.02)


def run_twin_episode(
    cal: Calibration,
    scenario: Scenario,
    robot: Partner,
    human: Partner,
    *,
    names: tuple[str, str],
    out_dir: str | os.PathLike[str],
    master_uri: str | None = None,
    seed: int | None = None,
    noise_seed: int = 0,
    settings: TwinSettings = TwinSettings(),
    frame_every_s: float = 0.0,
    view: bool = False,
    node_ready: Callable[[TwinNode, Bridge], None] | None = None,
) -> TwinEpisode:
    """One episode of ``robot`` and ``human`` on the twin of ``scenario`` (module docstring).
    ``frame_every_s`` > 0 draws offscreen frames that often (from states saved during the run,
    drawn after it, :data:`FRAME_SIZE`); ``view`` opens MuJoCo's viewer when a display
    exists. ``node_ready(node, bridge)``, if given, is called once both are up, just before the
    bridge runs (tests use it to pause motion capture or press the e-stop from a timer).
    Ctrl+C stops the bases (the bridge publishes zero twists), records what ran and re-raises."""
    with ExitStack() as stack:  # on the way out, in reverse: the node, the transport, the twin
        twin = TwinPhysics(cal, scenario)
        stack.callback(twin.close)
        if view:
            twin.open_viewer()
        transport = Ros1Transport(cal, master_uri)
        stack.callback(transport.close)
        bridge = Bridge(
            cal,
            transport,
            robot,
            human,
            scenario=scenario,
            rate_hz=settings.bridge_rate_hz,
            names=names,
            seed=seed,
            out_dir=Path(out_dir),
        )

        def end_run(outcome: str) -> None:  # the floor's truth ends the bridge's run (docstring)
            timer = threading.Timer(END_GRACE_TICKS / settings.bridge_rate_hz, bridge.request_stop)
            timer.daemon = True
            timer.start()

        node = TwinNode(
            twin,
            master_uri=master_uri,
            rate_hz=settings.mocap_rate_hz,
            latency_s=settings.latency_s,
            noise_m=settings.noise_m,
            noise_rad=settings.noise_rad,
            seed=noise_seed,
            on_outcome=end_run,
            snapshot_every_s=frame_every_s,
        )
        stack.callback(node.stop)
        _wait_for(node.connected, settings.connect_timeout_s, "the bridge and the twin to connect")
        node.start()
        if node_ready is not None:
            node_ready(node, bridge)
        bridge.run(settings.max_s)
        node.stop()  # the physics ends with the run; its states are complete
        frames = [twin.render(*FRAME_SIZE, qpos=qpos) for _, qpos in node.snapshots]
    forces = node.grip_forces
    return TwinEpisode(
        episode_path=bridge.episode_path,
        outcome=node.outcome,
        outcome_s=node.outcome_time_s,
        end_reason=bridge.end_reason,
        latencies_ms=[1e3 * v for v in bridge.latencies_s],
        trajectory=np.array(node.trajectory).reshape(-1, 4),
        grip_forces=np.array(forces).reshape(-1, 5),
        frames=frames,
    )


def _percentiles(values: Sequence[float]) -> dict[str, float | None]:
    v = np.asarray(values, dtype=np.float64)
    if v.size == 0:
        return {"p50": None, "p99": None, "max": None}
    return {
        "p50": float(np.percentile(v, 50)),
        "p99": float(np.percentile(v, 99)),
        "max": float(v.max()),
    }


def episode_record(result: TwinEpisode) -> dict[str, Any]:
    """The summary of one twin episode: :func:`~cocarry.eval.episode_metrics.episode_summary`
    of the bridge's episode (time, interaction force, fluency) with ``outcome`` and ``success``
    the twin's (the floor's truth; the bridge's own in ``bridge_outcome``), ``twin_time_s``
    (when the twin's outcome came, physics time), ``grip_force_mean_n`` (mean over the episode
    of each grip's spring force magnitude, both grips averaged), ``latency_ms`` (the bridge's
    command latency p50 / p99 / max) and the ``episode`` file."""
    if result.episode_path is None:
        raise RuntimeError("the bridge recorded no step: the twin's poses never reached it")
    summary = episode_summary(load_episode(result.episode_path))
    outcome = result.outcome or summary["outcome"]
    g = result.grip_forces
    magnitudes = (
        (np.hypot(g[:, 1], g[:, 2]) + np.hypot(g[:, 3], g[:, 4])) / 2 if len(g) else np.zeros(0)
    )
    return {
        **summary,
        "outcome": outcome,
        "success": outcome == "success",
        "bridge_outcome": summary["outcome"],
        "twin_time_s": result.outcome_s,
        "end_reason": result.end_reason,
        "grip_force_mean_n": float(magnitudes.mean()) if magnitudes.size else 0.0,
        "latency_ms": _percentiles(result.latencies_ms),
        "episode": str(result.episode_path),
    }


def write_episode_gif(
    result: TwinEpisode, cal: Calibration, scenario: Scenario, path: str | os.PathLike[str]
) -> tuple[Path, str]:
    """A GIF of the episode: the MuJoCo offscreen frames when there are any, else a top view
    drawn by :mod:`cocarry.sim.render` from the twin's published poses (mapped to planner
    coordinates) at :data:`GIF_FPS`. Returns the path and which of the two it is ("mujoco" or
    "top-view")."""
    frames = [f for f in result.frames if f is not None]
    if frames:
        return write_gif(frames, path, fps=GIF_FPS), "mujoco"
    traj = result.trajectory
    if len(traj) == 0:
        raise RuntimeError("no poses to draw: the twin published none")
    times = np.arange(0.0, traj[-1, 0] + 1e-9, 1.0 / GIF_FPS)
    rows = np.searchsorted(traj[:, 0], times).clip(0, len(traj) - 1)
    poses = cal.pose_to_planner(traj[rows, 1:4])
    sc = Scenario(
        table_init=poses[0],
        goal=scenario.goal,
        obstacles=scenario.obstacles,
        obstacle_sizes=scenario.obstacle_sizes,
        window=scenario.window,
        dt=1.0 / GIF_FPS,
        name=scenario.name,
    )
    return render_episode_gif(sc, poses, path, every=1), "top-view"


# -- many episodes ------------------------------------------------------------------------


def run_twin_eval(
    cal: Calibration,
    robot_spec: str,
    human_spec: str,
    scenarios: Sequence[dict],
    *,
    seed: int,
    out_dir: str | os.PathLike[str],
    master_uri: str | None = None,
    settings: TwinSettings = TwinSettings(),
    gif: str | os.PathLike[str] | None = None,
    frames_dir: str | os.PathLike[str] | None = None,
    view: bool = False,
    progress: Callable[[int, dict[str, Any]], None] | None = None,
) -> dict[str, Any]:
    """Every scenario on the twin, one episode each, on one ROS master (``master_uri``, else
    a private roscore: :func:`ros_master`); episodes under ``out_dir/episodes``. ``gif``
    writes the first episode's GIF; ``frames_dir`` keeps every episode's offscreen frames as
    PNGs (``frames_dir/ep-NNNNN/``); ``view`` opens MuJoCo's viewer where a display exists.
    ``progress(i, record)`` is called after each episode. Returns the summary (module
    docstring), also written to ``out_dir/summary.json``. A process's ROS node stays on the
    first master it met (rospy), so a second evaluation in one process must be given that
    master (a private one ends with the first evaluation). SIGTERM, like Ctrl+C, raises
    ``KeyboardInterrupt`` here (main thread), after the private master is stopped."""
    out = Path(out_dir)
    episodes_dir = out / "episodes"
    records: list[dict[str, Any]] = []
    gif_kind: str | None = None
    keep_frames = gif is not None or frames_dir is not None
    # SIGTERM ends the run as Ctrl+C does, so a private master is stopped on the way out
    with sigterm_interrupts(), ros_master(master_uri) as uri:
        for i, sc_dict in enumerate(scenarios):
            raise_if_terminated()
            scenario = Scenario.from_dict(sc_dict)
            ss = np.random.SeedSequence(seed, spawn_key=(i,))
            robot_rng, human_rng = (np.random.default_rng(s) for s in ss.spawn(2))
            noise_seed = int(ss.spawn(1)[0].generate_state(1)[0])
            robot = human = None
            try:
                robot = make_partner(robot_spec, "robot", robot_rng)
                human = make_partner(human_spec, "human", human_rng)
                result = run_twin_episode(
                    cal,
                    scenario,
                    robot,
                    human,
                    names=(robot_spec, human_spec),
                    out_dir=episodes_dir,
                    master_uri=uri,
                    seed=seed,
                    noise_seed=noise_seed,
                    settings=settings,
                    frame_every_s=1.0 / GIF_FPS if keep_frames and (i == 0 or frames_dir) else 0,
                    view=view,
                )
            finally:
                close_partners(*(p for p in (robot, human) if p is not None))
            record = {"index": i, **episode_record(result)}
            if gif is not None and i == 0:
                _, gif_kind = write_episode_gif(result, cal, scenario, gif)
            if frames_dir is not None:
                _write_frames(result.frames, Path(frames_dir) / f"ep-{i:05d}")
            records.append(record)
            if progress is not None:
                progress(i, record)
    all_latency = [v for r in records for v in (r["latency_ms"]["p50"], r["latency_ms"]["p99"])]
    summary = {
        "robot": robot_spec,
        "human": human_spec,
        "seed": seed,
        "where": "twin",
        "clock": "realtime",
        "calibration": cal.source,
        "settings": asdict(settings),
        **aggregate(records),
        "bridge_success_rate": (
            sum(r["bridge_outcome"] == "success" for r in records) / len(records)
            if records
            else 0.0
        ),
        "grip_force_mean_n": float(np.mean([r["grip_force_mean_n"] for r in records]))
        if records
        else None,
        "latency_ms_p50_max": max((v for v in all_latency[0::2] if v is not None), default=None),
        "latency_ms_p99_max": max((v for v in all_latency[1::2] if v is not None), default=None),
        "gif": None if gif is None else {"path": str(gif), "kind": gif_kind, "gl": GL_BACKEND},
        "per_episode": records,
    }
    atomic_write_text(out / "summary.json", json.dumps(summary, indent=2))
    return summary


def _write_frames(frames: Sequence[Any], directory: Path) -> None:
    """Offscreen frames as numbered PNGs (atomic writes), skipping missing ones."""
    for k, frame in enumerate(f for f in frames if f is not None):
        image = Image.fromarray(frame)
        atomic_write(directory / f"frame-{k:05d}.png", functools.partial(image.save, format="PNG"))
