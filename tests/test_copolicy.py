"""The co-policies' conventions and sampling: observation features, policy steps, the live
inputs, diffusion and bc sampling (shape, range, determinism, warm start), and loading."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from cocarry.models import bc, diffusion
from cocarry.models.checkpoint import CheckpointError, save_torch
from cocarry.models.copolicy import (
    EXECUTED,
    FRAME_STEP,
    HORIZON,
    OBS_DIM,
    OBS_STEPS,
    JointPolicy,
    load_policy,
    observation_features,
    policy_payload,
    recent_inputs,
    step_actions,
    step_states,
)
from cocarry.models.policy_config import default_config
from cocarry.sim.scenario import Scenario

SCENE = Scenario(
    table_init=[240.0, 120.0, 3.14],
    goal=[960.0, 180.0],
    obstacles=[[480.0, 300.0], [700.0, 100.0]],
    obstacle_sizes=[[50.0, 50.0], [60.0, 40.0]],
)
NORM = {
    "obs_mean": np.zeros(OBS_DIM, np.float32),
    "obs_std": np.ones(OBS_DIM, np.float32),
    "act_min": -np.ones(4, np.float32),
    "act_max": np.ones(4, np.float32),
}


def tiny(kind: str) -> JointPolicy:
    config = default_config(kind).with_overrides(d_model=16, layers=1, heads=2, bc_hidden=8)
    torch.manual_seed(0)
    if kind == "bc":
        return bc.BCPolicy(bc.make_net(config), config, NORM)
    return diffusion.DiffusionPolicy(diffusion.make_net(config), config, NORM)


def obs_of(seed: int = 0) -> np.ndarray:
    states = np.array([[600.0, 300.0, 0.3, 20.0, -5.0, 0.1]] * OBS_STEPS)
    states[:, 0] += np.arange(OBS_STEPS) * 2.0 + seed
    return observation_features(states, SCENE)


# ----------------------------------------------------------------------------- features


def test_features_at_a_known_state():
    f = observation_features(np.array([[600.0, 300.0, 0.0, 50.0, -25.0, 0.5]]), SCENE)
    assert f.shape == (1, OBS_DIM) and f.dtype == np.float32
    expected = [
        *(0.5, 0.5, 1.0, 0.0, 1.0, -0.5, 0.5, 0.3, -0.2),
        *(-0.1, 0.0, 0.5 * math.hypot(50, 50) / 1200),  # nearest: 120 px to the left
        *(100 / 1200, -200 / 600, 0.5 * math.hypot(60, 40) / 1200),
        *(0.0, 0.0, 0.0),  # only two obstacles: padding
    ]
    np.testing.assert_allclose(f[0], expected, atol=1e-6)


def test_features_order_obstacles_by_distance_and_pad_an_empty_scene():
    near_second = np.array([[690.0, 110.0, 0.0, 0.0, 0.0, 0.0]])
    f = observation_features(near_second, SCENE)[0]
    np.testing.assert_allclose(f[9:11], [10 / 1200, -10 / 600], atol=1e-6)
    empty = Scenario(table_init=[0, 0, 0], goal=[10, 10], obstacles=[], obstacle_sizes=[])
    g = observation_features(np.zeros((4, 6)), empty)
    assert g.shape == (4, OBS_DIM) and not g[:, 9:].any()


def test_step_actions_average_blocks_and_states_start_them():
    actions = np.arange(7 * 4, dtype=float).reshape(7, 4)
    steps = step_actions(actions)
    assert steps.shape == (7 // FRAME_STEP, 4)
    np.testing.assert_allclose(steps[1], actions[3:6].mean(0))
    np.testing.assert_array_equal(step_states(actions), actions[[0, 3]])


def test_recent_inputs_pad_the_start_and_average_the_human_blocks():
    states = np.tile([[600.0, 300.0, 0.0, 0.0, 0.0, 0.0]], (10, 1))
    states[:, 0] += np.arange(10)
    human = np.arange(9 * 2, dtype=float).reshape(9, 2)
    obs, h = recent_inputs(states[:1], human[:0], SCENE)
    assert obs.shape == (OBS_STEPS, OBS_DIM) and (obs == obs[0]).all() and not h.any()
    obs, h = recent_inputs(states, human, SCENE)  # now = frame 9: frames 3, 6, 9
    np.testing.assert_allclose(obs, observation_features(states[[3, 6, 9]], SCENE))
    np.testing.assert_allclose(h, [human[0:3].mean(0), human[3:6].mean(0), human[6:9].mean(0)])
    with pytest.raises(ValueError, match="one human force per finished frame"):
        recent_inputs(states, human[:5], SCENE)


# ----------------------------------------------------------------------------- sampling


@pytest.mark.parametrize("kind", ["diffusion", "diffusion-h", "bc"])
def test_samples_are_joint_sequences_in_range_and_deterministic_per_rng(kind):
    policy = tiny(kind)
    assert isinstance(policy, JointPolicy) and policy.kind == kind
    human = np.full((OBS_STEPS, 2), 0.3) if policy.uses_human_actions else None
    a = policy.sample(obs_of(), human, np.random.default_rng(1))
    b = policy.sample(obs_of(), human, np.random.default_rng(1))
    c = policy.sample(obs_of(), human, np.random.default_rng(2))
    assert a.shape == (HORIZON, 4) and np.all(np.abs(a) <= 1.0) and np.isfinite(a).all()
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    many = policy.sample_many(obs_of(), human, np.random.default_rng(1), 5)
    assert many.shape == (5, HORIZON, 4) and np.all(np.abs(many) <= 1.0)


def test_bc_repeats_one_joint_action_over_the_horizon():
    plan = tiny("bc").sample(obs_of(), None, np.random.default_rng(0))
    assert (plan == plan[EXECUTED]).all()


def test_diffusion_h_needs_the_human_forces_and_bad_shapes_are_named():
    with pytest.raises(ValueError, match="human_actions"):
        tiny("diffusion-h").sample(obs_of(), None, np.random.default_rng(0))
    with pytest.raises(ValueError, match="obs must have shape"):
        tiny("diffusion").sample(np.zeros((2, OBS_DIM)), None, np.random.default_rng(0))
    with pytest.raises(ValueError, match="warm_start"):
        tiny("diffusion").sample(
            obs_of(), None, np.random.default_rng(0), warm_start=np.zeros((3, 4))
        )


def test_warm_start_changes_the_plan_and_follows_the_shifted_plan():
    policy = load_policy("diffusion")
    rng = np.random.default_rng
    cold = policy.sample(obs_of(), None, rng(0))
    ramp = np.linspace(-0.8, 0.8, HORIZON)[:, None] * np.ones(4)
    reverse = ramp[::-1].copy()
    warm = policy.sample(obs_of(), None, rng(0), warm_start=ramp)
    warm_rev = policy.sample(obs_of(), None, rng(0), warm_start=reverse)
    assert not np.allclose(warm, cold)

    def dist(a, b):
        return float(np.abs(a - b).mean())

    assert dist(warm, ramp) < dist(warm, reverse)
    assert dist(warm_rev, reverse) < dist(warm_rev, ramp)
    # fewer steps than requested run from the warm plan: one step is still a full sample
    one = policy.sample(obs_of(), None, rng(0), warm_start=ramp, steps=1)
    assert one.shape == (HORIZON, 4)


# ----------------------------------------------------------------------------- loading


@pytest.mark.parametrize("kind", ["diffusion", "diffusion-h", "bc"])
def test_shipped_policies_load_by_name_and_are_cached(kind):
    policy = load_policy(kind)
    assert policy.kind == kind and load_policy(kind) is policy
    assert policy.meta["checkpoint"].endswith(".pt")


def test_loading_names_the_file_and_the_problem(tmp_path):
    with pytest.raises(CheckpointError, match="no such checkpoint"):
        load_policy(tmp_path / "missing.pt")
    with pytest.raises(CheckpointError, match="no best.pt or last.pt"):
        load_policy(tmp_path)
    vrnn = tmp_path / "vrnn.pt"
    save_torch(vrnn, {"format": "cocarry-vrnn", "format_version": 1})
    with pytest.raises(CheckpointError, match=f"{vrnn}: not a cocarry-copolicy checkpoint"):
        load_policy(vrnn)
    policy = tiny("diffusion")
    good = policy_payload(policy.net, policy.config, NORM)  # type: ignore[attr-defined]
    shrunk = {**good, "config": {**good["config"], "d_model": 32, "heads": 2}}
    save_torch(tmp_path / "shrunk.pt", shrunk)
    with pytest.raises(CheckpointError, match="has shape"):
        load_policy(tmp_path / "shrunk.pt")
    save_torch(tmp_path / "good.pt", good)
    assert load_policy(tmp_path / "good.pt").kind == "diffusion"


class _Pickled:
    pass


def test_weights_only_loading_refuses_a_pickled_object(tmp_path):
    path = tmp_path / "evil.pt"
    torch.save({"format": "cocarry-copolicy", "payload": _Pickled()}, path)
    with pytest.raises(CheckpointError, match=f"{path}: not a loadable checkpoint"):
        load_policy(path)
