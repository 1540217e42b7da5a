"""The VRNN receding-horizon planner: scoring, offline planning, the partner protocol (real time:
test_realtime.py)."""

import numpy as np
import pytest
import torch

from cocarry.models.motion import MotionModel
from cocarry.models.vrnn import VRNN, VRNNConfig
from cocarry.partners.protocol import PartnerError, make_partner, observation
from cocarry.planners.scoring import plan_deviation, score_candidates
from cocarry.planners.vrnn_planner import PlannerConfig, VRNNPlanner
from cocarry.sim import geometry
from cocarry.sim.scenario import Scenario

SC = Scenario(
    table_init=[300, 300, 0],
    goal=[900, 300],
    obstacles=[[600, 300]],
    obstacle_sizes=[[50, 50]],
    name="t",
)


@pytest.fixture(scope="module")
def random_model():
    torch.manual_seed(0)
    return MotionModel(VRNN(VRNNConfig(history=10, length=40)))


def straight(y: float, x_end: float = 800.0, n: int = 60) -> np.ndarray:
    xs = np.linspace(320, x_end, n)
    return np.stack([xs, np.full(n, y), np.zeros(n)], axis=1)


def test_scorer_ranks_a_colliding_future_below_a_clear_one():
    through = straight(300.0)  # drives into the obstacle at x = 600
    around = straight(150.0)  # passes above it
    scores, codes = score_candidates(np.stack([through, around]), SC, 5.0, 5.0)
    assert codes.tolist() == [geometry.OBSTACLE, geometry.NONE]
    assert scores[1] > scores[0]


def test_scorer_rewards_reaching_the_goal_early():
    far = straight(150.0, x_end=700.0)
    reach = np.concatenate(
        [straight(150.0, x_end=700.0)[:30], np.linspace([700, 150, 0], [900, 300, 0], 30)]
    )
    scores, codes = score_candidates(np.stack([far, reach]), SC, 5.0, 5.0)
    assert codes[1] == geometry.SUCCESS and scores[1] > scores[0]
    # a penalty counts every step after the collision: colliding later costs less
    early = np.concatenate(
        [np.linspace([320, 300, 0], [580, 300, 0], 20), np.tile([580, 300, 0], (40, 1))]
    )
    late = np.concatenate(
        [np.linspace([320, 300, 0], [580, 300, 0], 50), np.tile([580, 300, 0], (10, 1))]
    )
    s, c = score_candidates(np.stack([early, late]), SC, 5.0, 5.0)
    assert c.tolist() == [geometry.OBSTACLE, geometry.OBSTACLE] and s[1] > s[0]


def test_clearance_margin_charges_steps_near_a_wall_linearly():
    # theta = 0: the drawing's box reaches 29.5 px above the centre, so y = 39.5 leaves 10 px
    # to the top wall; x = 200 is far from the obstacle and the other walls
    near = np.tile([200.0, 39.5, 0.0], (20, 1))
    clear = np.tile([200.0, 139.5, 0.0], (20, 1))  # 110 px from the wall: beyond the margin
    futures = np.stack([near, clear])
    plain, _ = score_candidates(futures, SC, 5.0, 5.0)
    margin, _ = score_candidates(
        futures, SC, 5.0, 5.0, clearance_margin=40.0, clearance_penalty=2.0
    )
    assert margin[0] == pytest.approx(plain[0] - 20 * 2.0 * (1 - 10 / 40))
    assert margin[1] == pytest.approx(plain[1])


def test_rotation_penalty_charges_each_radian_turned_even_across_the_wrap():
    steady = straight(150.0)
    turning = steady.copy()
    turning[:, 2] = np.linspace(-0.3, 0.3, 60) % (2 * np.pi)  # 0.6 rad in all, through 2 pi -> 0
    futures = np.stack([steady, turning])
    plain, _ = score_candidates(futures, SC, 5.0, 5.0)
    charged, _ = score_candidates(futures, SC, 5.0, 5.0, rotation_penalty=2.0)
    assert charged[0] == pytest.approx(plain[0])
    assert charged[1] == pytest.approx(plain[1] - 2.0 * 0.6)


def test_plan_deviation_compares_the_overlap_with_the_rest_of_the_tracked_plan():
    plan = straight(150.0, x_end=900.0, n=60)
    on_track = plan[3:]  # the same path, 3 steps on
    beside = on_track + [0.0, 12.0, 0.0]
    dev = plan_deviation(np.stack([on_track, beside, plan[:57]]), plan, elapsed=3)
    assert dev[:2] == pytest.approx([0.0, 12.0])
    assert dev[2] == pytest.approx(3 * (900 - 320) / 59)  # the stale plan lags 3 steps of 9.8 px
    assert plan_deviation(np.stack([on_track]), plan, elapsed=60).tolist() == [0.0]


def obs_at(step: int, pose, last=(0.0, 0.0)) -> dict:
    state = np.r_[pose, 0.0, 0.0, 0.0]
    return observation(step / 30, step, state, np.asarray(last))


def test_plans_every_frame_offline_and_tracks_its_plan(random_model):
    cfg = PlannerConfig(realtime=False, n_candidates=8, plan_every=1)
    p = VRNNPlanner("robot", np.random.default_rng(0), cfg, model=random_model)
    p.reset(SC.to_dict())
    for t in range(5):
        a = p.act(obs_at(t, SC.table_init))
        assert a.shape == (2,) and np.all(np.abs(a) <= 1)
    d = p.diagnostics
    assert (
        d.cycles == 5 and d.fallback_frames == 0 and d.plan_age_frames == []
    )  # offline: no ages kept
    assert d.candidates.shape == (8, 90, 3) and d.scores.shape == (8,)
    assert np.array_equal(p.last_plan, d.candidates[d.chosen])


def test_same_seed_same_plans(random_model):
    def plans(seed):
        p = VRNNPlanner(
            "robot",
            np.random.default_rng(seed),
            PlannerConfig(realtime=False, n_candidates=8),
            model=random_model,
        )
        p.reset(SC.to_dict())
        return [p.act(obs_at(t, SC.table_init)).tolist() for t in range(3)], p.last_plan.copy()

    (a1, p1), (a2, p2), (_, p3) = plans(1), plans(1), plans(2)
    assert a1 == a2 and np.array_equal(p1, p2) and not np.array_equal(p1, p3)


def test_team_allocation_gives_each_end_its_share(random_model):
    cfg = PlannerConfig(realtime=False, n_candidates=8, allocation="team", pace="lead")
    robot = VRNNPlanner("robot", np.random.default_rng(3), cfg, model=random_model)
    human = VRNNPlanner("human", np.random.default_rng(3), cfg, model=random_model)
    for p in (robot, human):
        p.reset(SC.to_dict())
    a_r, a_h = robot.act(obs_at(0, SC.table_init)), human.act(obs_at(0, SC.table_init))
    full = robot.controller.act(obs_at(0, SC.table_init), robot._waypoint(0))
    assert np.allclose(a_r, full[:2]) and np.allclose(a_h, full[2:])


def test_options_in_the_partner_spec():
    with pytest.raises(PartnerError, match="key=value"):
        make_partner("idle?oops", "robot", np.random.default_rng(0))
    with pytest.raises(PartnerError, match="does not take options"):
        make_partner("idle?x=1", "robot", np.random.default_rng(0))
    with pytest.raises(ValueError, match="allocation"):
        PlannerConfig(allocation="both")
    with pytest.raises(ValueError, match="noise_correlation"):
        PlannerConfig(noise_correlation=1.2)
    with pytest.raises(ValueError, match="clearance_margin"):
        PlannerConfig(clearance_margin=-1.0)
    planner = make_partner(
        "vrnn-offline?noise_correlation=0.5&clearance_margin=20", "robot", np.random.default_rng(0)
    )
    assert planner.config.noise_correlation == 0.5 and planner.config.clearance_margin == 20.0


@pytest.mark.parametrize(
    "options, message",
    [
        ({"n_candidates": "1e9x"}, "n_candidates must be an integer, got '1e9x'"),
        ({"n_candidates": 2.5}, "n_candidates must be an integer"),
        ({"realtime": 2}, "realtime must be true or false"),
        ({"horizon_s": float("nan")}, "horizon_s must be a finite number"),
    ],
)
def test_planner_options_of_the_wrong_type_are_named(options, message):
    with pytest.raises(ValueError, match=message):
        PlannerConfig(**options)
