"""A person's timing for robot ends (issue 22): the reaction time before the first push and
brief idle spells, in :class:`Hesitation`, the VRNN planner's ``pace="person"`` and Dec-RRT's
``hesitate`` / ``effort`` options."""

import numpy as np
import pytest
import torch

from cocarry.data.episode_loop import run_episode
from cocarry.models.motion import MotionModel
from cocarry.models.vrnn import VRNN, VRNNConfig
from cocarry.partners.protocol import PartnerError, make_partner, observation
from cocarry.planners.human_timing import Hesitation
from cocarry.planners.vrnn_planner import FRAME, PlannerConfig, VRNNPlanner, _Cycle
from cocarry.sim.scenario import Scenario

SC = Scenario(
    table_init=[300, 300, 0],
    goal=[900, 300],
    obstacles=[[700, 100]],
    obstacle_sizes=[[30, 30]],
    name="timing",
)


def idle_runs(flags: np.ndarray) -> list[int]:
    """Lengths (frames) of the runs of True in ``flags``."""
    edges = np.diff(np.r_[0, flags.astype(int), 0])
    return list(np.flatnonzero(edges == -1) - np.flatnonzero(edges == 1))


def test_hesitation_waits_a_reaction_time_then_idles_at_its_rate():
    h = Hesitation(np.random.default_rng(3), start_latency_s=0.5, rate=0.08, spell_s=0.36)
    starts, spells, carried = [], [], 0
    for _ in range(300):  # 300 episodes of 20 s
        h.reset()
        flags = np.array([h.idle() for _ in range(600)])
        first = int(np.argmax(~flags))
        starts.append(first)
        spells += idle_runs(flags[first:])
        carried += 600 - first
    starts_s = np.array(starts) * FRAME
    # (a spell may start right after the reaction: rarely, the first push comes later still)
    assert starts_s.min() >= 0.6 * 0.5 - FRAME and np.percentile(starts_s, 95) <= 1.4 * 0.5 + FRAME
    assert starts_s.mean() == pytest.approx(0.5, abs=0.03)
    assert len(spells) / (carried * FRAME) == pytest.approx(0.08, rel=0.15)
    assert np.mean(spells) * FRAME == pytest.approx(0.36 + FRAME / 2, rel=0.15)


def test_hesitation_is_seeded_and_can_be_switched_off():
    def flags(seed: int) -> list[bool]:
        h = Hesitation(np.random.default_rng(seed))
        h.reset()
        return [h.idle() for _ in range(3000)]

    assert flags(1) == flags(1) and flags(1) != flags(2)
    never = Hesitation(np.random.default_rng(0), start_latency_s=0.0, rate=0.0)
    never.reset()
    assert not any(never.idle() for _ in range(3000))
    with pytest.raises(ValueError, match="rate"):
        Hesitation(np.random.default_rng(0), rate=-1.0)


@pytest.fixture(scope="module")
def random_model():
    torch.manual_seed(0)
    return MotionModel(VRNN(VRNNConfig(history=10, length=40, frame_skip=3)))


def person_run(model: MotionModel, seed: int, **options) -> np.ndarray:
    cfg = PlannerConfig(realtime=False, n_candidates=8, **options)
    robot = VRNNPlanner("robot", np.random.default_rng(seed), cfg, model=model)
    human = make_partner("sim-human", "human", np.random.default_rng(seed))
    return run_episode(SC, robot, human, max_steps=240).actions[:, :2]


def test_pace_person_reacts_late_pushes_below_full_strength_and_hesitates(random_model):
    person = person_run(
        random_model, 4, pace="person", effort=0.6, start_latency_s=0.5, hesitation_rate=0.5
    )
    lead = person_run(random_model, 4, pace="lead")
    strength = np.hypot(person[:, 0], person[:, 1])
    assert np.all(strength[: round(0.6 * 0.5 / FRAME)] == 0.0)  # the reaction time
    assert np.hypot(lead[0, 0], lead[0, 1]) == pytest.approx(1.0)  # lead pushes at once
    first = int(np.argmax(strength > 0))
    idle_spells = idle_runs(strength[first:] == 0.0)
    assert len(idle_spells) >= 1  # 8 s at 0.5 spells per second
    pushing = strength[strength > 0]
    assert pushing.max() <= 1.0 + 1e-12 and pushing.min() >= 0.2 - 1e-12
    assert pushing.mean() < 0.95  # lead: always 1
    # the timing has its own random stream: the candidates are those lead draws, and the push
    # points where lead's does, only weaker
    obs = observation(
        0.0, 0, np.array([300.0, 300.0, 0.0, 30.0, 0.0, 0.0]), np.zeros(2), np.zeros(2)
    )
    acts, drawn = {}, {}
    for pace in ("lead", "person"):
        cfg = PlannerConfig(
            realtime=False, n_candidates=8, pace=pace, start_latency_s=0.0, hesitation_rate=0.0
        )
        planner = VRNNPlanner("robot", np.random.default_rng(4), cfg, model=random_model)
        planner.reset(SC)
        acts[pace], drawn[pace] = planner.act(obs), planner.diagnostics.candidates
    assert np.array_equal(drawn["lead"], drawn["person"])
    norm = np.hypot(*acts["person"])
    assert 0.2 <= norm < 1.0 and acts["person"] / norm == pytest.approx(acts["lead"])


def test_pace_person_is_deterministic_and_checks_its_options(random_model):
    first = person_run(random_model, 7, pace="person")
    assert np.array_equal(first, person_run(random_model, 7, pace="person"))
    assert not np.array_equal(first, person_run(random_model, 8, pace="person"))
    planner = make_partner("vrnn-offline?pace=person&effort=0.6", "robot", np.random.default_rng(0))
    assert planner.config.pace == "person" and planner.config.effort == 0.6
    for bad, match in (
        ("effort=0", "effort"),
        ("effort=1.5", "effort"),
        ("hesitation_s=-1", "hesitation_s"),
    ):
        with pytest.raises((ValueError, PartnerError), match=match):
            make_partner(f"vrnn-offline?pace=person&{bad}", "robot", np.random.default_rng(0))


def test_rrt_effort_and_hesitation():
    def run(spec: str) -> np.ndarray:
        robot = make_partner(spec, "robot", np.random.default_rng(2))
        human = make_partner("sim-human", "human", np.random.default_rng(2))
        return run_episode(SC, robot, human, max_steps=150).actions[:, :2]

    full = np.hypot(*run("rrt-offline?max_checks=2000").T)
    assert full[5:].max() == pytest.approx(1.0)
    half = np.hypot(*run("rrt-offline?max_checks=2000&effort=0.5").T)
    assert half.max() == pytest.approx(0.5)
    timed = np.hypot(*run("rrt-offline?max_checks=2000&hesitate=true").T)
    assert np.all(timed[: round(0.6 * 0.5 / FRAME)] == 0.0) and timed.max() == pytest.approx(1.0)
    for bad in ("effort=0", "effort=2", "effort=true", "hesitate=3"):
        with pytest.raises((ValueError, PartnerError), match=bad.split("=")[0]):
            make_partner(f"rrt-offline?{bad}", "robot", np.random.default_rng(0))


def straight_planner(model: MotionModel, spread: float = 0.0, **options) -> VRNNPlanner:
    """A ``pace="person"`` planner (no reaction time, no idle spells) whose every cycle plans
    two futures at 30 px/s along +x from the start: the chosen one straight, the other ending
    ``2 * spread`` aside, so the candidates' RMS spread at their end is ``spread``."""
    cfg = PlannerConfig(
        realtime=False, pace="person", start_latency_s=0.0, hesitation_rate=0.0, **options
    )
    planner = VRNNPlanner("robot", np.random.default_rng(0), cfg, model=model)
    k = model.frame_skip

    def cycle(request):
        steps = np.arange(1, planner.horizon + 1)[:, None]
        x = 300.0 + 30.0 * FRAME * k * steps
        ends = np.array([0.0, 2.0])[:, None, None] * spread
        plans = np.concatenate(
            [np.broadcast_to(x, (2, len(steps), 1)), 300.0 + ends * steps / len(steps)], axis=2
        )
        plans = np.concatenate([plans, np.zeros((2, len(steps), 1))], axis=2)
        return _Cycle(plans, np.array([1.0, 0.0]), 0, request.level)

    planner._run_cycle = cycle  # type: ignore[method-assign]
    planner.reset(SC)
    return planner


def moving_at(frame: int, speed: float) -> dict:
    """The observation of the table at the start pose moving at ``speed`` px/s along +x."""
    state = np.array([300.0, 300.0, 0.0, speed, 0.0, 0.0])
    return observation(frame * FRAME, frame, state, np.zeros(2), np.zeros(2))


def test_pace_person_holds_back_where_the_candidates_spread(random_model):
    """Candidates whose end points spread wider than doubt_px (as before a choice of side)
    scale the push by doubt_px / spread; a narrow spread leaves it alone."""

    def strength(spread: float) -> float:
        planner = straight_planner(random_model, spread, effort=0.7, doubt_px=25.0)
        return float(np.hypot(*planner.act(moving_at(0, 30.0))))

    narrow, wide = strength(10.0), strength(50.0)
    assert narrow == pytest.approx(0.7)  # effort, at the plan's own pace (ratio 1)
    assert wide == pytest.approx(0.7 * 25.0 / 50.0)


def test_pace_person_acts_on_the_speed_it_read_speed_delay_s_ago(random_model):
    """The late feedback: speed_gain times the plan's speed less the table's speed as read
    speed_delay_s ago. The table slows from the plan's 30 px/s to 20 at frame 6; the ratio
    answers at once, the feedback 3 frames (0.1 s) later."""

    def strengths(gain: float) -> list[float]:
        planner = straight_planner(
            random_model, effort=0.4, effort_tau_s=1e-3, speed_gain=gain, speed_delay_s=0.1
        )
        speeds = [30.0] * 6 + [20.0] * 6
        return [float(np.hypot(*planner.act(moving_at(f, v)))) for f, v in enumerate(speeds)]

    late = strengths(0.02)
    assert late[:6] == pytest.approx([0.4] * 6)  # at the plan's pace: effort
    assert late[6:9] == pytest.approx([0.4 * 30 / 20] * 3)  # the ratio, before the reading
    assert late[9:] == pytest.approx([0.4 * 30 / 20 + 0.02 * (30 - 20)] * 3)
    assert strengths(0.0)[9:] == pytest.approx([0.4 * 30 / 20] * 3)
    with pytest.raises(ValueError, match="speed_gain"):
        PlannerConfig(speed_gain=-0.1)
