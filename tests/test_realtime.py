"""Real-time planning: planning apart from control, degradation, the fallback, and the runner's
real-time clock. Nothing here depends on how fast the machine is: slow planning is made with
gates the test opens, and the clock is simulated."""

import threading

import numpy as np
import pytest
import torch

from cocarry.data.episode_loop import run_episode
from cocarry.data.pacing import RealtimeClock
from cocarry.models.motion import MotionModel
from cocarry.models.vrnn import VRNN, VRNNConfig
from cocarry.partners.basic import Idle
from cocarry.partners.protocol import observation
from cocarry.planners.background import CycleLog, PlanningThread
from cocarry.planners.rrt import DecRRT
from cocarry.planners.vrnn_planner import PlannerConfig, VRNNPlanner
from cocarry.sim.scenario import Scenario

SC = Scenario(
    table_init=[300, 300, 0],
    goal=[900, 300],
    obstacles=[[600, 300]],
    obstacle_sizes=[[50, 50]],
    name="t",
)
WAIT = 30.0  # s: generous bound for a thread hand-off (only reached when something is broken)


class GatedModel:
    """A motion model whose rollouts wait until the test lets one through (a planner as slow as
    the test wants); every other attribute is the wrapped model's."""

    def __init__(self, inner: MotionModel) -> None:
        self.inner = inner
        self.blocking = False
        self.gate = threading.Semaphore(0)
        self.entered = threading.Semaphore(0)

    def __getattr__(self, name):
        return getattr(self.inner, name)

    def rollout_from(self, *args, **kwargs):
        if self.blocking:
            self.entered.release()
            assert self.gate.acquire(timeout=WAIT), "the test never opened the gate"
        return self.inner.rollout_from(*args, **kwargs)


@pytest.fixture
def gated():
    torch.manual_seed(0)
    return GatedModel(MotionModel(VRNN(VRNNConfig(history=10, length=40))))


def obs_at(step: int, pose=SC.table_init, partner_force=None) -> dict:
    return observation(step / 30, step, np.r_[pose, 0.0, 0.0, 0.0], np.zeros(2), partner_force)


def realtime_planner(model, **options) -> VRNNPlanner:
    """A real-time planner at the full-strength pace (no reaction time or idle spells, so
    every action shows whether it tracks a plan or complies)."""
    cfg = PlannerConfig(realtime=True, n_candidates=8, pace="lead", **options)
    planner = VRNNPlanner("robot", np.random.default_rng(0), cfg, model=model)
    model.blocking = (
        True  # warm-up (made above) passes; every cycle from here on waits for the gate
    )
    planner.reset(SC.to_dict())
    return planner


def finish_one(model: GatedModel, planner: VRNNPlanner) -> None:
    """Let exactly one waiting cycle finish and wait until the worker has published it."""
    assert model.entered.acquire(timeout=WAIT), "no planning cycle started"
    done = planner._worker.completed + 1
    model.gate.release()
    for _ in range(int(WAIT / 0.005)):
        if planner._worker.completed >= done:
            return
        threading.Event().wait(0.005)
    raise AssertionError("the released cycle never finished")


def test_act_answers_while_a_cycle_is_in_progress_and_complies_meanwhile(gated):
    p = realtime_planner(gated, partner_force="sensor")
    push = np.array([0.6, -0.3])
    actions = [p.act(obs_at(t, partner_force=push)) for t in range(10)]  # the first cycle is stuck
    assert gated.entered.acquire(timeout=WAIT) and p._worker.busy
    assert p.diagnostics.cycles == 0 and p.diagnostics.fallback_frames == 10
    assert all(np.array_equal(a, push) for a in actions)  # follows the partner's push
    gated.gate.release()
    p.close()


def test_a_slow_planner_keeps_replanning_and_degrades(gated):
    p = realtime_planner(gated)
    frame = 0
    for expected in (1, 2, 3):
        p.act(obs_at(frame))
        threading.Event().wait(0.12)  # this cycle takes longer than plan_every frames (0.1 s)
        finish_one(gated, p)
        frame += 3
        p.act(obs_at(frame))  # adopts the finished plan and asks for the next one
        assert p.diagnostics.cycles == expected
    assert p.diagnostics.late == 3 and p.diagnostics.degraded == 2
    assert p.diagnostics.level == 2 and p._level == 3  # one rung down per late cycle
    n, horizon = p.levels[2]
    assert p.diagnostics.candidates.shape[:2] == (n, horizon) and n < 8
    gated.gate.release()
    p.close()


def test_a_stalled_planner_stops_tracking_its_plan_and_follows_the_partner(gated):
    p = realtime_planner(gated, partner_force="sensor")
    pull = np.array([-0.4, 0.2])
    p.act(obs_at(0, partner_force=pull))
    finish_one(gated, p)
    assert not np.array_equal(p.act(obs_at(1, partner_force=pull)), pull)  # tracks its fresh plan
    # the planner now stalls: no cycle finishes while the episode goes on
    acts = {t: p.act(obs_at(t, partner_force=pull)) for t in range(2, 40)}
    limit = p.max_age_frames
    assert p.diagnostics.cycles == 1
    assert all(np.array_equal(a, pull) for t, a in acts.items() if t > limit)  # never against it
    assert p.planning_stats()["plan_age_ms_max"] == pytest.approx(39 / 30 * 1e3)
    gated.gate.release()
    p.close()


def test_a_plan_is_never_tracked_past_its_horizon(gated):
    cfg = PlannerConfig(
        realtime=False,
        n_candidates=4,
        horizon_s=1.0,
        lookahead_s=0.5,
        plan_every=1000,
        partner_force="sensor",
        pace="lead",
    )
    p = VRNNPlanner("robot", np.random.default_rng(0), cfg, model=gated)
    p.reset(SC.to_dict())
    push = np.array([0.3, 0.3])
    acts = [p.act(obs_at(t, partner_force=push)) for t in range(30)]
    reach = p.horizon - p.lookahead_frames  # the last frame whose waypoint lies on the plan
    assert p.diagnostics.cycles == 1
    assert not any(np.array_equal(a, push) for a in acts[:reach])
    assert all(np.array_equal(a, push) for a in acts[reach + 1 :])


def test_warm_up_is_paid_when_the_planner_is_made(gated):
    cfg = PlannerConfig(n_candidates=8)
    first = VRNNPlanner("robot", np.random.default_rng(0), cfg, model=gated)
    second = VRNNPlanner("robot", np.random.default_rng(1), cfg, model=gated)
    assert first.warmup_ms > 0 and second.warmup_ms == 0  # once per model and process
    assert first.planning_stats()["warmup_ms"] == first.warmup_ms
    first.close()
    second.close()


def test_planning_thread_drops_stale_work_and_reports_errors():
    gate = threading.Event()
    seen = []

    def plan(request):
        seen.append(request)
        if request == "boom":
            raise RuntimeError("planner broke")
        gate.wait(WAIT)
        return request * 2

    worker = PlanningThread(plan)
    worker.submit(0, 1)
    for _ in range(int(WAIT / 0.005)):
        if seen:
            break
        threading.Event().wait(0.005)
    worker.submit(1, 2)
    worker.submit(2, 3)  # replaces 2 before it started
    gate.set()
    for _ in range(int(WAIT / 0.005)):
        if worker.completed == 2:
            break
        threading.Event().wait(0.005)
    assert seen == [1, 3] and worker.latest().result == 6 and worker.latest().frame == 2
    worker.reset()
    assert worker.latest() is None and worker.completed == 0
    worker.submit(3, "boom")
    for _ in range(int(WAIT / 0.005)):
        if len(seen) == 3 and not worker.busy:
            break
        threading.Event().wait(0.005)
    with pytest.raises(RuntimeError, match="planner broke"):
        worker.latest()
    worker.close()


def test_the_cycle_log_counts_late_cycles_and_reports_them_in_ms_and_per_second():
    log = CycleLog()
    for seconds in (0.05, 0.2, 0.08):  # one late of three, at a 0.1 s period
        log.record(seconds, 0.1)
    log.plan_age_frames += [0, 1, 2, 3]
    log.fallback_frames = 2
    stats = log.summary(True, 30, 1 / 30, warmup_ms=7.0)
    assert (log.cycles, log.late, log.plan_ms) == (3, 1, pytest.approx(80.0))
    assert stats["mode"] == "realtime" and stats["late_cycles"] == 1 and stats["warmup_ms"] == 7.0
    assert stats["cycles"] == 3 and stats["plans_per_s"] == pytest.approx(3.0)  # 3 in 1 s
    assert stats["cycle_ms_p50"] == pytest.approx(80.0)
    assert stats["plan_age_ms_max"] == pytest.approx(100.0)  # 3 frames
    assert stats["fallback_frames"] == 2 and stats["frames"] == 30
    assert CycleLog().summary(False, 0, 1 / 30)["mode"] == "offline"


class SlowRobot:
    """Takes 50 ms of (simulated) time per act, 1.5 frames: each action is applied one step late."""

    def __init__(self, clock: "FakeTime") -> None:
        self.clock = clock
        self.asked: list[int] = []

    def reset(self, scenario: dict) -> None:
        self.asked.clear()

    def act(self, obs: dict) -> np.ndarray:
        self.asked.append(obs["step"])
        self.clock.t += 0.05
        return np.array([0.1 * (1 + obs["step"]), 0.0])


class FakeTime:
    def __init__(self) -> None:
        self.t = 100.0
        self.slept = 0.0

    def now(self) -> float:
        return self.t

    def sleep(self, seconds: float) -> None:
        self.t += seconds
        self.slept += seconds


def test_the_realtime_clock_delivers_late_actions_late():
    fake = FakeTime()
    robot = SlowRobot(fake)
    clock = RealtimeClock(now=fake.now, sleep=fake.sleep)
    ep = run_episode(SC, robot, Idle(), max_steps=7, clock=clock)
    assert robot.asked == [0, 2, 4, 6]  # busy for the step after each call
    # step t applies the action asked for at t - 1 (held in between): 0, a0, a0, a2, a2, a4, a4
    assert ep.actions[:, 0].tolist() == pytest.approx([0.0, 0.1, 0.1, 0.3, 0.3, 0.5, 0.5])
    timing = ep.extra["timing"]
    assert timing["late_actions"] == 4 and timing["robot_calls"] == 4
    assert timing["act_ms_p50"] == pytest.approx(50.0)
    assert timing["held_frames"] == 4  # steps 0, 2, 4, 6 reuse the previous action
    assert fake.t == pytest.approx(100.0 + 6 / 30 + 0.05)  # paced: the episode took its own time


def test_the_realtime_clock_applies_quick_actions_in_their_own_step():
    fake = FakeTime()

    class Quick(Idle):
        def act(self, obs):
            return np.array([0.5, 0.0])

    ep = run_episode(
        SC, Quick(), Idle(), max_steps=5, clock=RealtimeClock(now=fake.now, sleep=fake.sleep)
    )
    assert ep.actions[:, 0].tolist() == [0.5] * 5
    assert ep.extra["timing"]["late_actions"] == 0 and ep.extra["timing"]["held_frames"] == 0
    assert fake.slept == pytest.approx(4 / 30)


def test_offline_episodes_record_no_timing():
    ep = run_episode(SC, Idle(), Idle(), max_steps=3)
    assert "timing" not in ep.extra


def test_realtime_dec_rrt_searches_on_its_worker_thread():
    robot = DecRRT(
        "robot",
        np.random.default_rng(0),
        realtime=True,
        max_checks=2000,
        initial_max_checks=60000,
        initial_budget=60.0,
    )
    robot.reset(SC.to_dict())  # the first path is searched here, before the first frame
    assert robot.path is not None
    threads: list[str] = []
    plan = robot._tracking.planner.plan

    def spy(*args, **kwargs):
        threads.append(threading.current_thread().name)
        return plan(*args, **kwargs)

    robot._tracking.planner.plan = spy
    try:
        for t in range(5):
            assert robot.act(obs_at(t)).shape == (2,)
        for _ in range(int(WAIT / 0.005)):
            if robot._tracking.worker.completed:
                break
            threading.Event().wait(0.005)
        robot.act(obs_at(5))
    finally:
        robot.close()
        del robot._tracking.planner.plan
    assert threads and set(threads) == {"cocarry-rrt"}
    stats = robot.planning_stats()
    assert stats["mode"] == "realtime" and stats["cycles"] >= 1 and stats["fallback_frames"] == 0


def test_a_real_time_planner_is_refused_by_the_offline_clock_and_gets_the_realtime_one(gated):
    p = VRNNPlanner("robot", np.random.default_rng(0), PlannerConfig(n_candidates=8), model=gated)
    with pytest.raises(ValueError, match="cannot run on the offline clock.*vrnn-offline"):
        run_episode(SC, p, Idle(), max_steps=3, clock="offline")
    ep = run_episode(SC, p, Idle(), max_steps=3)  # auto: real time, 0.1 s of wall time
    p.close()
    assert ep.extra["timing"]["robot_calls"] == 3 and ep.extra["planner"]["mode"] == "realtime"


def test_eval_teams_reports_real_time_diagnostics(tmp_path):
    import json

    from cocarry.ui.cli import main

    out, summary = tmp_path / "hil", tmp_path / "hil.json"
    code = main(
        [
            "eval",
            "teams",
            "--robot",
            "vrnn?n_candidates=8",
            "--human",
            "sim-human",
            "--maps",
            "unseen",
            "--episodes",
            "1",
            "--max-steps",
            "20",
            "--out",
            str(out),
            "--json",
            str(summary),
        ]
    )
    result = json.loads(summary.read_text())
    assert code == 0 and result["clock"] == "realtime"
    assert result["planner"]["cycles"] >= 1 and result["act_ms_p99"]["max"] is not None
    episode = result["per_episode"][0]
    assert episode["timing"]["robot_calls"] == 20 and episode["planner"]["frames"] == 20
