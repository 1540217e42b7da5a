"""The VRNN planner's ``pace`` option: ``"model"`` pushes as hard as the chosen future's own
velocity needs (issue 22), ``"lead"`` at full strength towards a waypoint ahead."""

import numpy as np
import pytest
import torch

from cocarry.data.episode_loop import run_episode
from cocarry.models.motion import MotionModel
from cocarry.models.vrnn import VRNN, VRNNConfig
from cocarry.partners.protocol import PartnerError, make_partner
from cocarry.planners.control import allocate_team, pace_wrench
from cocarry.planners.vrnn_planner import FRAME, PlannerConfig, VRNNPlanner, _Cycle
from cocarry.sim.dynamics import step
from cocarry.sim.params import DEFAULT_PARAMS
from cocarry.sim.scenario import Scenario

SC = Scenario(
    table_init=[300, 300, 0],
    goal=[900, 300],
    obstacles=[[700, 100]],
    obstacle_sizes=[[30, 30]],
    name="pace",
)
SLOW, FAST, SWITCH = 8.0, 18.0, 105  # px/s before / from frame SWITCH on (one end alone: <= 25)
AHEAD = round(PlannerConfig().pace_ahead_s * 30)  # frames: the robot reads the plan this far on


@pytest.fixture(scope="module", params=[1, 3], ids=["skip1", "skip3"])
def random_model(request):
    torch.manual_seed(0)
    return MotionModel(VRNN(VRNNConfig(history=10, length=40, frame_skip=request.param)))


def scripted_speed(frame: float) -> float:
    return SLOW if frame < SWITCH else FAST


def scripted_planner(model: MotionModel, pace: str, **options) -> VRNNPlanner:
    """A planner whose every cycle chooses one straight future along +x, at the scripted speed
    of each of its frames, from the pose it planned from."""
    planner = VRNNPlanner(
        "robot",
        np.random.default_rng(0),
        PlannerConfig(realtime=False, pace=pace, **options),
        model=model,
    )
    k = model.frame_skip

    def cycle(request):
        start = request.history.poses[request.history.seen - 1]
        frames = request.frame + np.arange(1, planner.horizon * k + 1)
        x = start[0] + np.cumsum([scripted_speed(f - 1) * FRAME for f in frames])
        plan = np.stack([x, np.full_like(x, start[1]), np.full_like(x, start[2])], axis=1)[
            k - 1 :: k
        ]
        return _Cycle(plan[None], np.zeros(1), 0, request.level)

    planner._run_cycle = cycle  # type: ignore[method-assign]
    return planner


def test_pace_wrench_is_the_inverse_dynamics_of_closing_the_gap():
    p = DEFAULT_PARAMS
    held = pace_wrench([20.0, -5.0, 0.1], [20.0, -5.0, 0.1], 0.5)
    assert held == pytest.approx(
        [20.0 * 2 / 50, -5.0 * 2 / 50, 0.1 * p.angular_damping / p.force_scale]
    )
    # tau at most one frame: the wrench that reaches the target in one step of the dynamics
    theta = 0.3
    w = pace_wrench([3.0, 0.0, 0.05], [4.0, 1.0, 0.06], p.dt)
    action = allocate_team(w, theta, normalize=None)
    state = np.array([[0.0, 0.0, theta, 3.0, 0.0, 0.05]])
    after, _ = step(state, action[None], p)
    assert after[0, 3:6] == pytest.approx([4.0, 1.0, 0.06])
    with pytest.raises(ValueError, match="tau_s"):
        pace_wrench([0.0, 0.0, 0.0], [1.0, 0.0, 0.0], 0.0)


def test_pace_model_follows_the_plans_speed_below_full_strength(random_model):
    idle = make_partner("idle", "human", np.random.default_rng(0))
    ep = run_episode(SC, scripted_planner(random_model, "model"), idle, max_steps=150)
    speed = np.hypot(ep.states[:, 3], ep.states[:, 4])
    force = np.hypot(ep.actions[:, 0], ep.actions[:, 1])
    assert force.mean() < 0.8 and force.max() <= 1.0 + 1e-12
    assert speed[SWITCH - AHEAD - 15 : SWITCH - AHEAD].mean() == pytest.approx(SLOW, abs=1.0)
    assert np.abs(ep.states[:150, 5]).max() < 1e-6  # the plan does not turn: neither does it
    assert speed[135:150].mean() == pytest.approx(FAST, abs=1.5)
    # the default pushes at full strength, whatever the plan's pace
    lead = run_episode(
        SC,
        scripted_planner(random_model, "lead"),
        make_partner("idle", "human", np.random.default_rng(0)),
        max_steps=150,
    )
    assert np.hypot(lead.actions[:, 0], lead.actions[:, 1])[5:].mean() == pytest.approx(1.0)


def test_vrnn_offline_with_pace_model_is_deterministic(random_model):
    def run(seed: int) -> np.ndarray:
        cfg = PlannerConfig(realtime=False, pace="model", n_candidates=8)
        robot = VRNNPlanner("robot", np.random.default_rng(seed), cfg, model=random_model)
        human = make_partner("sim-human", "human", np.random.default_rng(seed))
        return run_episode(SC, robot, human, max_steps=40).actions

    first = run(4)
    assert np.array_equal(first, run(4))
    assert not np.array_equal(first, run(5))


def test_pace_option_from_the_spec_and_checked():
    planner = make_partner("vrnn-offline?pace=model", "robot", np.random.default_rng(0))
    assert planner.config.pace == "model" and PlannerConfig().pace == "person"
    for spec in ("vrnn-offline?pace=fast", "vrnn?pace=fast"):
        with pytest.raises((ValueError, PartnerError), match="option pace must be one of"):
            make_partner(spec, "robot", np.random.default_rng(0))
    with pytest.raises(ValueError, match="pace_tau_s"):
        PlannerConfig(pace_tau_s=0.0)


def test_pace_smooth_filters_the_target_velocity_across_plan_switches(random_model):
    planner = scripted_planner(random_model, "model", pace_smooth_s=0.4)
    planner.reset(SC)
    first = planner._smooth_pace(np.array([10.0, 0.0, 0.0]))
    assert first == pytest.approx([10.0, 0.0, 0.0])  # starts at the plan's own velocity
    step_up = planner._smooth_pace(np.array([20.0, 0.0, 0.1]))
    assert step_up == pytest.approx([10.0 + FRAME / 0.4 * 10.0, 0.0, FRAME / 0.4 * 0.1])
    for _ in range(150):  # 5 s = 12.5 time constants
        last = planner._smooth_pace(np.array([20.0, 0.0, 0.1]))
    assert last == pytest.approx([20.0, 0.0, 0.1], abs=1e-3)
    unfiltered = scripted_planner(random_model, "model")
    unfiltered.reset(SC)
    assert unfiltered._smooth_pace(np.array([20.0, 0.0, 0.1])) == pytest.approx([20.0, 0.0, 0.1])
    # in an episode: the step in the plan's speed reaches the robot's push gradually
    runs = {}
    for smooth in (0.0, 0.4):
        robot = scripted_planner(random_model, "model", pace_smooth_s=smooth)
        idle = make_partner("idle", "human", np.random.default_rng(0))
        runs[smooth] = run_episode(SC, robot, idle, max_steps=150).actions[:, :2]
    jump = {k: np.abs(np.diff(a, axis=0)).max() for k, a in runs.items()}
    assert jump[0.4] < jump[0.0]
    with pytest.raises(ValueError, match="pace_smooth_s"):
        PlannerConfig(pace_smooth_s=-0.1)
