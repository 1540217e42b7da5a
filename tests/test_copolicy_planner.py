"""The co-policy partners (``diffusion``, ``diffusion-h``, ``bc`` and their ``-offline`` forms):
the partner protocol, alignment of plans by age, warm starts, the poses of ``last_plan``,
the real-time path with a policy the test holds back, options, and Table I's co-policy
source. Stand-in policies keep the tests fast and independent of trained weights; one test
samples an untrained diffusion policy built with the model's own constructors."""

import threading

import numpy as np
import pytest

from cocarry.data.episode_loop import run_episode
from cocarry.models.copolicy import EXECUTED, FRAME_STEP, HORIZON, OBS_DIM, OBS_STEPS
from cocarry.partners.basic import Idle
from cocarry.partners.protocol import (
    PartnerError,
    make_partner,
    observation,
    registered_partners,
    resolve_factory,
)
from cocarry.planners.copolicy import CoPolicyConfig, CoPolicyPlanner, roll_plan, shifted_plan
from cocarry.sim import dynamics
from cocarry.sim.scenario import Scenario

SC = Scenario(
    table_init=[300, 300, 0],
    goal=[900, 300],
    obstacles=[[600, 450]],
    obstacle_sizes=[[50, 50]],
    name="t",
)
WAIT = 30.0  # s: generous bound for a thread hand-off (only reached when something is broken)
NAMES = ("diffusion", "diffusion-h", "bc")


class ScriptedPolicy:
    """A stand-in co-policy: each plan's rows are a ramp of joint actions plus noise from the
    caller's generator (so seeds matter), every call recorded; ``gate`` (if set) holds each
    sample until the test releases it."""

    obs_steps, horizon, frame_step = OBS_STEPS, HORIZON, FRAME_STEP

    def __init__(self, kind: str = "diffusion", noise: float = 0.1) -> None:
        self.kind = kind
        self.uses_human_actions = kind == "diffusion-h"
        self.meta: dict = {}
        self.noise = noise
        self.calls: list[dict] = []
        self.gate: threading.Semaphore | None = None
        self.entered = threading.Semaphore(0)

    def sample(self, obs, human_actions, rng, *, warm_start=None, steps=None):
        assert obs.shape == (OBS_STEPS, OBS_DIM)
        self.calls.append(
            {"obs": obs.copy(), "human": human_actions, "warm": warm_start, "steps": steps}
        )
        if self.gate is not None:
            self.entered.release()
            assert self.gate.acquire(timeout=WAIT), "the test never opened the gate"
        ramp = np.linspace(0.2, 0.8, HORIZON)[:, None] * np.array([1.0, -0.5, 0.6, 0.3])
        plan = np.clip(ramp + self.noise * rng.standard_normal((HORIZON, 4)), -1, 1)
        self.calls[-1]["plan"] = plan
        return plan

    def sample_many(self, obs, human_actions, rng, n, *, warm_start=None, steps=None):
        return np.stack(
            [
                self.sample(obs, human_actions, rng, warm_start=warm_start, steps=steps)
                for _ in range(n)
            ]
        )


def planner(kind="diffusion", policy=None, role="robot", seed=0, **options) -> CoPolicyPlanner:
    policy = policy or ScriptedPolicy(kind)
    cfg = CoPolicyConfig(kind=kind, **{"realtime": False, **options})
    p = CoPolicyPlanner(role, np.random.default_rng(seed), cfg, policy=policy)
    if isinstance(policy, ScriptedPolicy):
        policy.calls.clear()  # the warm-up's
    p.reset(SC.to_dict())
    return p


def obs_at(step, state=None, own=(0.0, 0.0), partner_force=None) -> dict:
    state = np.r_[SC.table_init, 0.0, 0.0, 0.0] if state is None else state
    return observation(step / 30, step, np.asarray(state, float), np.asarray(own), partner_force)


def test_the_six_names_are_registered_and_resolve():
    for kind in NAMES:
        for name in (kind, f"{kind}-offline"):
            assert name in registered_partners()
            assert callable(resolve_factory(name))


@pytest.mark.parametrize("kind", NAMES)
@pytest.mark.parametrize("role", ["robot", "human"])
def test_an_offline_episode_applies_its_own_part_of_each_plan(kind, role):
    policy = ScriptedPolicy(kind)
    p = planner(kind, policy, role=role)
    other = Idle()
    robot, human = (p, other) if role == "robot" else (other, p)
    ep = run_episode(SC, robot, human, max_steps=40)
    own = slice(0, 2) if role == "robot" else slice(2, 4)
    actions = ep.actions[:, own]
    assert actions.shape == (40, 2) and np.all(np.abs(actions) <= 1)
    assert len(policy.calls) == 40 // FRAME_STEP + 1  # one plan per policy step
    # offline: every plan is used from the frame it was made at, its row EXECUTED held 3 frames
    assert p.plan is not None and np.allclose(actions[-1], p.plan[EXECUTED, own])
    assert np.allclose(actions[36:39], actions[36])
    assert p.planning_stats()["cycles"] == len(policy.calls)
    p.reset(SC.to_dict())
    assert p.last_plan is None and p.plan is None and p.planning_stats()["cycles"] == 0
    p.close()


def test_same_seed_same_episode_other_seed_another():
    def run(seed):
        return run_episode(SC, planner(seed=seed), Idle(), max_steps=30).actions

    assert np.array_equal(run(3), run(3))
    assert not np.array_equal(run(3), run(4))


def test_the_human_input_is_the_partners_force_sensed_or_estimated():
    push = np.array([0.5, -0.25])
    for source in ("estimate", "sensor"):
        policy = ScriptedPolicy("diffusion-h")
        p = planner("diffusion-h", policy, partner_force=source)
        assert p.wants_partner_force == (source == "sensor")
        run_episode(SC, p, Pusher(push), max_steps=13)
        last = policy.calls[-1]["human"]  # the plan at frame 12: forces of frames 3-5, 6-8, 9-11
        assert last.shape == (OBS_STEPS, 2) and np.allclose(last, push, atol=1e-6)
    p = planner("diffusion")
    run_episode(SC, p, Idle(), max_steps=4)
    assert p.policy.calls[-1]["human"] is None  # only diffusion-h gets the human's forces


class Pusher(Idle):
    """A human partner that always pushes the same way."""

    def __init__(self, push: np.ndarray) -> None:
        self.push = push

    def act(self, obs):
        return self.push.copy()


def test_a_plan_is_used_by_its_age_and_not_past_its_rows():
    p = planner(partner_force="sensor")
    pull = np.array([-0.3, 0.2])
    p.act(obs_at(0, partner_force=pull))
    plan = p.plan.copy()
    rows = [p._row(f) for f in range(0, 3 * HORIZON)]  # walk along it without replanning
    for f, row in enumerate(rows):
        i = EXECUTED + f // FRAME_STEP
        if i < HORIZON:
            assert np.array_equal(row, plan[i])
        else:
            assert row is None  # used up: the partner complies instead


def test_warm_start_passes_the_previous_plan_shifted_by_the_steps_elapsed():
    policy = ScriptedPolicy()
    p = planner(policy=policy, steps=4)
    for t in range(7):
        p.act(obs_at(t))
    first, second, third = policy.calls
    assert first["warm"] is None and second["steps"] == 4
    plan1 = first["plan"]
    assert np.array_equal(second["warm"], np.vstack([plan1[1:], plan1[-1:]]))
    assert np.array_equal(third["warm"], shifted_plan(second["plan"], 1))
    assert p.planning_stats()["warm_started_cycles"] == 2
    assert shifted_plan(plan1, HORIZON) is None
    assert np.array_equal(shifted_plan(plan1, 3)[-4:], np.repeat(plan1[-1:], 4, axis=0))

    cold = ScriptedPolicy()
    q = planner(policy=cold, warm_start=False)
    for t in range(7):
        q.act(obs_at(t))
    assert all(c["warm"] is None for c in cold.calls)
    bc = ScriptedPolicy("bc")
    r = planner("bc", bc)
    for t in range(7):
        r.act(obs_at(t))
    assert all(c["warm"] is None and c["steps"] is None for c in bc.calls)


def test_last_plan_is_the_plan_rolled_through_the_simulator():
    p = planner()
    state = np.array([320.0, 310.0, 0.2, 12.0, -5.0, 0.1])
    p.act(obs_at(0, state=state))
    poses = p.last_plan
    assert poses.shape == (HORIZON - EXECUTED, 3)
    s = state[None].copy()
    expected = []
    for row in p.plan[EXECUTED:]:
        for _ in range(FRAME_STEP):
            s, _ = dynamics.step(s, row[None])
        expected.append(s[0, :3].copy())
    assert np.allclose(poses, expected)
    assert np.allclose(roll_plan(state, p.plan[EXECUTED:]), expected)


@pytest.mark.parametrize(
    "spec, message",
    [
        ("diffusion?steps=0", "steps must be an integer >= 1, got 0"),
        ("diffusion-offline?steps=fast", "steps must be an integer >= 1, got 'fast'"),
        ("bc-offline?steps=4", "bc option steps"),
        ("diffusion?warm_start=maybe", "warm_start must be true or false"),
        ("diffusion-h?partner_force=guess", "partner_force must be one of"),
        ("diffusion?max_plan_age_s=-1", "max_plan_age_s must be a number > 0"),
        ("diffusion?kind=bc", "kind is the partner's name"),
        ("diffusion?speed=2", "does not take options"),
        ("diffusion?model=/nonexistent/policy.pt", "option model="),
    ],
)
def test_bad_options_are_partner_errors_naming_the_option(spec, message):
    with pytest.raises(PartnerError, match=message):
        make_partner(spec, "robot", np.random.default_rng(0))


def test_a_model_of_another_kind_is_refused(tmp_path, monkeypatch):
    import cocarry.planners.copolicy as module

    monkeypatch.setattr(module, "load_policy", lambda spec: ScriptedPolicy("bc"))
    with pytest.raises(PartnerError, match="holds a 'bc' policy, not 'diffusion'"):
        make_partner(f"diffusion-offline?model={tmp_path}", "robot", np.random.default_rng(0))


# ------------------------------------------------------------------------------- real time


def live_planner(policy: ScriptedPolicy, **options) -> CoPolicyPlanner:
    cfg = CoPolicyConfig(kind=policy.kind, realtime=True, **options)
    p = CoPolicyPlanner("robot", np.random.default_rng(0), cfg, policy=policy)
    policy.gate = threading.Semaphore(0)  # warm-up (above) passed; every cycle now waits
    policy.calls.clear()
    p.reset(SC.to_dict())
    return p


def finish_one(policy: ScriptedPolicy, p: CoPolicyPlanner) -> None:
    """Let exactly one waiting cycle finish and wait until the worker has published it."""
    assert policy.entered.acquire(timeout=WAIT), "no planning cycle started"
    done = p._worker.completed + 1
    policy.gate.release()
    for _ in range(int(WAIT / 0.005)):
        if p._worker.completed >= done:
            return
        threading.Event().wait(0.005)
    raise AssertionError("the released cycle never finished")


def test_real_time_act_never_waits_and_complies_until_a_plan_comes():
    policy = ScriptedPolicy()
    p = live_planner(policy, partner_force="sensor")
    assert p.realtime and p.warmup_ms >= 0
    push = np.array([0.6, -0.3])
    # the first cycle is held back by the gate: act still answers every frame, following the push
    actions = [p.act(obs_at(t, partner_force=push)) for t in range(10)]
    assert policy.entered.acquire(timeout=WAIT) and p._worker.busy
    assert all(np.array_equal(a, push) for a in actions)
    assert p.diagnostics.fallback_frames == 10 and p.diagnostics.cycles == 0
    policy.gate.release()  # the held cycle (the newest request when the worker took it) ends
    for _ in range(int(WAIT / 0.005)):
        if p._worker.completed:
            break
        threading.Event().wait(0.005)
    a = p.act(obs_at(10, partner_force=push))  # ... and its plan is used by its age
    age = 10 - p._plan_frame
    assert 0 < age <= 10 and p.diagnostics.cycles == 1
    assert np.allclose(a, p.plan[EXECUTED + age // FRAME_STEP, :2])
    assert p.planning_stats()["plan_age_ms_max"] == pytest.approx(age / 30 * 1e3)
    for _ in range(4):  # let the cycles asked for meanwhile pass
        policy.gate.release()
    p.close()


def test_a_stale_plan_is_dropped_for_the_partners_push():
    policy = ScriptedPolicy()
    p = live_planner(policy, partner_force="sensor", max_plan_age_s=0.2)
    pull = np.array([-0.4, 0.2])
    p.act(obs_at(0, partner_force=pull))
    finish_one(policy, p)
    assert not np.array_equal(p.act(obs_at(1, partner_force=pull)), pull)  # its fresh plan
    acts = {t: p.act(obs_at(t, partner_force=pull)) for t in range(2, 20)}  # the worker stalls
    assert p.diagnostics.cycles == 1 and p.max_age_frames == 6
    assert all(np.array_equal(a, pull) for t, a in acts.items() if t > 6)
    assert not any(np.array_equal(a, pull) for t, a in acts.items() if t <= 6)
    policy.gate.release()
    p.close()
    with pytest.raises(RuntimeError, match="after close"):
        p.act(obs_at(21))


def test_a_real_time_partner_runs_on_the_real_time_clock():
    from cocarry.data.pacing import clock_kind

    policy = ScriptedPolicy()
    p = CoPolicyPlanner("robot", np.random.default_rng(0), CoPolicyConfig(), policy=policy)
    assert clock_kind("auto", p, Idle()) == "realtime"
    with pytest.raises(ValueError, match="diffusion-offline"):
        clock_kind("offline", p, Idle())
    p.close()
    q = planner()
    assert clock_kind("auto", q, Idle()) == "offline"


# ------------------------------------------------------------------ an untrained diffusion


def test_an_untrained_diffusion_policy_plans_an_episode():
    torch = pytest.importorskip("torch")
    from cocarry.models.diffusion import DiffusionPolicy, make_net
    from cocarry.models.policy_config import PolicyConfig

    torch.manual_seed(0)
    cfg = PolicyConfig(d_model=16, layers=1, heads=2)
    norm = {
        "obs_mean": np.zeros(OBS_DIM, np.float32),
        "obs_std": np.ones(OBS_DIM, np.float32),
        "act_min": -np.ones(4, np.float32),
        "act_max": np.ones(4, np.float32),
    }
    policy = DiffusionPolicy(make_net(cfg), cfg, norm)

    def run(seed):
        p = planner("diffusion", policy, seed=seed, steps=2)
        return run_episode(SC, p, Idle(), max_steps=12).actions

    a = run(0)
    assert a.shape == (12, 4) and np.all(np.abs(a) <= 1) and np.array_equal(a, run(0))


# ----------------------------------------------------------------------------- Table I


def test_table_one_source_rolls_the_policy_in_closed_loop():
    from cocarry.eval.plans import CoPolicyPlans

    policy = ScriptedPolicy("diffusion-h")
    source = CoPolicyPlans(policy, name="diffusion-h", history_frames=12)
    assert source.frame_step == FRAME_STEP and source.wants_actions
    states = np.zeros((13, 6))
    states[:, 0] = 300 + np.arange(13)
    states[:, 3] = 30.0
    history = np.hstack([states, np.full((13, 4), 0.2)])
    plans = source.plans(history, SC, 5, 30 // FRAME_STEP, np.random.default_rng(0))
    assert plans.shape == (5, 10, 3) and np.isfinite(plans).all()
    assert len(policy.calls) == 5 * 10  # a fresh plan every policy step, for each sample
    # the first step of each sample holds its first plan's EXECUTED row for FRAME_STEP frames
    again = source.plans(history, SC, 5, 10, np.random.default_rng(0))
    assert np.array_equal(plans, again)
    assert not np.allclose(plans[0], plans[1])  # samples differ


def test_the_policy_inputs_read_only_the_recent_window_and_equal_the_full_history():
    from cocarry.models.copolicy import recent_inputs
    from cocarry.planners.copolicy import policy_inputs

    rng = np.random.default_rng(0)
    states = [
        np.r_[rng.uniform(100, 500, 2), rng.uniform(0, 6), rng.normal(0, 20, 3)] for _ in range(40)
    ]
    human = [rng.uniform(-1, 1, 2) for _ in range(39)]
    for t in (1, 5, 9, 10, 11, 40):
        obs, h = policy_inputs(states[:t], human[: t - 1], SC)
        full_obs, full_h = recent_inputs(
            np.asarray(states[:t]), np.asarray(human[: t - 1]).reshape(-1, 2), SC
        )
        assert np.array_equal(obs, full_obs) and np.array_equal(h, full_h)
    with pytest.raises(ValueError):
        policy_inputs(states, human[:-1], SC)
