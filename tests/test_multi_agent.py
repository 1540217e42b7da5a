"""The PettingZoo face: PettingZoo's own API tests, the joint-action order, shared rewards,
per-agent episode ends and infos, seeding, and rejection of bad actions."""

import math

import numpy as np
import pytest
from pettingzoo.test import api_test, parallel_api_test, parallel_seed_test
from pettingzoo.utils.conversions import parallel_to_aec_wrapper
from pettingzoo.utils.wrappers import ClipOutOfBoundsWrapper, OrderEnforcingWrapper

from _scenes import NEAR_GOAL, OPEN
from cocarry import table_carry_v0
from cocarry.sim.multi_agent import TableCarryParallelEnv
from cocarry.sim.scenario import Scenario
from cocarry.sim.table_carry import TableCarryEnv

DT = 1.0 / 30.0

# The drawing's left edge (x - 95.5) is 14.5 px from the window's left edge.
NEAR_WALL = Scenario(
    table_init=[110.0, 300.0, 0.0],
    goal=[1000.0, 300.0],
    obstacles=[],
    obstacle_sizes=[],
    name="test/near-wall",
)


def push(robot, human):
    return {
        "robot": np.asarray(robot, dtype=np.float32),
        "human": np.asarray(human, dtype=np.float32),
    }


def test_module_convention_and_metadata():
    par = table_carry_v0.parallel_env()
    assert isinstance(par, TableCarryParallelEnv)
    assert par.metadata["name"] == "table_carry_v0"
    assert par.metadata["is_parallelizable"] is True
    assert par.metadata["render_fps"] == 30
    assert set(par.metadata["render_modes"]) == {"human", "rgb_array"}
    assert par.possible_agents == ["robot", "human"]
    aec = table_carry_v0.env()
    assert isinstance(aec, OrderEnforcingWrapper) and isinstance(aec.env, ClipOutOfBoundsWrapper)
    raw = table_carry_v0.raw_env()  # parallel_to_aec adds its own OrderEnforcingWrapper
    assert isinstance(raw.env, parallel_to_aec_wrapper)
    assert isinstance(raw.unwrapped, TableCarryParallelEnv)
    for agent in par.possible_agents:
        assert par.action_space(agent).shape == (2,) and par.action_space(agent).dtype == np.float32
        assert par.observation_space(agent).shape == (9,)
    assert par.observation_space("robot") is par.observation_space("human")


def test_pettingzoo_parallel_api():
    parallel_api_test(table_carry_v0.parallel_env(), num_cycles=200)
    parallel_api_test(table_carry_v0.parallel_env(max_steps=20), num_cycles=50)  # truncation


@pytest.mark.filterwarnings("ignore:We recommend agents to be named")  # "robot"/"human" by design
def test_pettingzoo_aec_api():
    api_test(table_carry_v0.env(), num_cycles=200)


def test_pettingzoo_seed_test():
    parallel_seed_test(lambda: table_carry_v0.parallel_env(map_set="unseen"), num_cycles=100)


def test_same_seed_same_trajectories_and_scenarios():
    def run(seed):
        env = table_carry_v0.parallel_env()
        rng = np.random.default_rng(123)
        names, obs_seq = [], []
        for episode in range(3):
            obs, infos = env.reset(seed=seed if episode == 0 else None)
            names.append(infos["robot"]["scenario"])
            for _ in range(15):
                obs, *_ = env.step(push(rng.uniform(-1, 1, 2), rng.uniform(-1, 1, 2)))
                obs_seq.append(obs["robot"])
        return names, np.array(obs_seq)

    names_a, obs_a = run(7)
    names_b, obs_b = run(7)
    assert names_a == names_b
    np.testing.assert_array_equal(obs_a, obs_b)
    other = [run(s)[0] for s in (1, 2, 3)]
    assert any(names != names_a for names in other)  # the seed picks the scenarios


def test_joint_action_order_robot_then_human():
    env = TableCarryParallelEnv(scenario=OPEN)
    env.reset(seed=0)
    # Robot pushes up the screen (-y), human down (+y): the moment (L/2) cos(th) (F2y - F1y)
    # = 0.5 * (50 + 50) = +50 is clipped to pi/2, so theta = (pi/2) dt^2 / 2 (counter-clockwise).
    obs, rewards, *_, infos = env.step(push([0, -1], [0, 1]))
    assert obs["robot"][8] == pytest.approx(0.5 * (math.pi / 2) * DT**2)
    assert infos["robot"]["robot_force"].tolist() == [0.0, -50.0]
    assert infos["robot"]["human_force"].tolist() == [0.0, 50.0]
    # Pulling apart along the table: (F1 - F2) . (p1 - p2) = (100, 0) . (156, 0) at theta ~ 0.
    env.reset(seed=0)
    *_, infos = env.step(push([1, 0], [-1, 0]))
    assert infos["human"]["interaction_force"] == pytest.approx(100 * 156)
    assert infos["human"]["table_pose"][:2].tolist() == pytest.approx([600.0, 300.0])


def test_matches_single_agent_env_and_shares_reward():
    par = TableCarryParallelEnv(map_set="train")
    single = TableCarryEnv(map_set="train")
    obs_p, info_p = par.reset(seed=5)
    obs_s, info_s = single.reset(seed=5)
    assert info_p["robot"]["scenario"] == info_s["scenario"]
    rng = np.random.default_rng(0)
    for _ in range(30):
        joint = rng.uniform(-1.2, 1.2, 4).astype(np.float32)
        obs_p, rew_p, term_p, trunc_p, info_p = par.step(push(joint[:2], joint[2:]))
        obs_s, rew_s, term_s, trunc_s, info_s = single.step(joint)
        for agent in ("robot", "human"):
            np.testing.assert_array_equal(obs_p[agent], obs_s)
            assert rew_p[agent] == rew_s
            assert term_p[agent] == term_s and trunc_p[agent] == trunc_s
            assert info_p[agent].keys() == info_s.keys()
            np.testing.assert_array_equal(info_p[agent]["table_pose"], info_s["table_pose"])
            assert info_p[agent]["step"] == info_s["step"]
    # Each agent owns its observation and info.
    obs_p["robot"][0] = -1.0
    info_p["robot"]["extra"] = 1
    assert obs_p["human"][0] != -1.0 and "extra" not in info_p["human"]


def test_success_ends_the_episode_for_both_agents():
    env = TableCarryParallelEnv(scenario=NEAR_GOAL)
    env.reset(seed=0)
    for _ in range(200):
        *_, terms, truncs, infos = env.step(push([1, 0], [1, 0]))
        if terms["robot"]:
            break
    assert terms == {"robot": True, "human": True} and truncs == {"robot": False, "human": False}
    assert infos["robot"]["success"] is True and infos["human"]["collision"] is None
    assert env.agents == []
    with pytest.raises(RuntimeError, match="reset"):
        env.step(push([0, 0], [0, 0]))


def test_wall_collision_and_truncation():
    env = TableCarryParallelEnv(scenario=NEAR_WALL)
    env.reset(seed=0)
    for _ in range(200):
        *_, terms, _, infos = env.step(push([-1, 0], [-1, 0]))
        if terms["human"]:
            break
    assert infos["human"]["collision"] == "wall" and infos["robot"]["success"] is False

    env = TableCarryParallelEnv(scenario=OPEN, max_steps=3)
    env.reset(seed=0)
    for step in range(1, 4):
        *_, terms, truncs, infos = env.step(push([0, 0], [0, 0]))
        assert infos["robot"]["step"] == step
    assert step == infos["robot"]["step"] == 3
    assert truncs == {"robot": True, "human": True} and terms == {"robot": False, "human": False}
    assert env.agents == []


@pytest.mark.parametrize(
    ("actions", "message"),
    [
        ({"robot": [0.0, np.nan], "human": [0.0, 0.0]}, "agent 'robot' contains NaN"),
        ({"robot": [0.0, 0.0], "human": [0.0, np.inf]}, "agent 'human' contains NaN or inf"),
        ({"robot": [0.0, 0.0, 0.0], "human": [0.0, 0.0]}, r"agent 'robot' must have shape \(2,\)"),
        ({"robot": [0.0, 0.0]}, r"missing for agent\(s\) \['human'\]"),
        ({"robot": [0.0, 0.0], "human": [0.0, 0.0], "dog": [0.0, 0.0]}, "unknown agent 'dog'"),
    ],
)
def test_bad_actions_raise_value_error(actions, message):
    env = TableCarryParallelEnv(scenario=OPEN)
    env.reset(seed=0)
    with pytest.raises(ValueError, match=message):
        env.step(actions)
    with pytest.raises(ValueError, match="unknown agent"):
        env.action_space("dog")


def test_out_of_range_forces_are_clipped():
    env = TableCarryParallelEnv(scenario=OPEN)
    env.reset(seed=0)
    *_, infos = env.step(push([3.0, 0.0], [-0.5, 0.0]))
    assert infos["robot"]["robot_force"].tolist() == [50.0, 0.0]
    assert infos["robot"]["human_force"].tolist() == [-25.0, 0.0]


def test_aec_env_moves_the_table_once_both_agents_acted():
    aec = table_carry_v0.env(scenario=OPEN)
    aec.reset(seed=0)
    assert aec.agent_selection == "robot"
    aec.step(np.array([1.0, 0.0], dtype=np.float32))
    assert aec.agent_selection == "human"
    np.testing.assert_array_equal(aec.observe("human")[:2], [600.0, 300.0])  # not moved yet
    aec.step(np.array([1.0, 0.0], dtype=np.float32))
    obs, reward, terminated, truncated, info = aec.last()
    # Both push +x from rest: a = 100 / 2 = 50 px/s^2, x += a dt^2 / 2.
    assert obs[0] == pytest.approx(600.0 + 0.5 * 50.0 * DT**2)
    assert info["step"] == 1 and not terminated and not truncated
    # PettingZoo's ClipOutOfBoundsWrapper rejects NaN itself (its assertion), before the env.
    with pytest.raises(AssertionError, match="nan"):
        aec.step(np.array([np.nan, 0.0], dtype=np.float32))


def test_rgb_array_render(monkeypatch):
    monkeypatch.setenv("SDL_VIDEODRIVER", "dummy")
    env = table_carry_v0.parallel_env(render_mode="rgb_array", scenario=OPEN, render_scale=0.5)
    env.reset(seed=0)
    env.step(push([1, 0], [1, 0]))
    frame = env.render()
    assert frame.shape == (300, 600, 3) and frame.dtype == np.uint8
    env.close()
