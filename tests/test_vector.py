"""The batched vector env: Gymnasium 1.x vector API, equality with looped single-table runs,
next-step auto-reset of exactly the finished tables, seeding and rejection of bad input."""

import math

import numpy as np
import pytest
from gymnasium.vector import AutoresetMode, SyncVectorEnv
from gymnasium.vector.utils import batch_space
from gymnasium.wrappers.vector import NormalizeObservation, RecordEpisodeStatistics

from _scenes import NEAR_GOAL, OPEN
from cocarry.sim import geometry
from cocarry.sim.batch import BatchSim
from cocarry.sim.geometry import PackedScenes
from cocarry.sim.maps import MapError
from cocarry.sim.scenario import Scenario
from cocarry.sim.table_carry import TableCarryEnv
from cocarry.sim.vector import INFO_KEYS, TableCarryVectorEnv

DT = 1.0 / 30.0
# Robot tip 40.5 px short of the obstacle's left face (460 - 25).
NEAR_OBSTACLE = Scenario(
    table_init=[300.0, 300.0, 0.0],
    goal=[1000.0, 300.0],
    obstacles=[[460.0, 300.0]],
    obstacle_sizes=[[50.0, 50.0]],
    name="test/near-obstacle",
)
# Drawing's left edge (x - 95.5) 14.5 px from the window's edge.
NEAR_WALL = Scenario(
    table_init=[110.0, 300.0, 3.0],
    goal=[1000.0, 300.0],
    obstacles=[],
    obstacle_sizes=[],
    name="test/near-wall",
)
POOL = [OPEN, NEAR_GOAL, NEAR_OBSTACLE, NEAR_WALL]
# Per scenario: a joint push that ends the episode (or, in OPEN, wanders until truncation).
HEADING = np.array([[0.0, 0.0, 0.0, 0.0], [1, 0, 1, 0], [1, 0, 1, 0], [-1, 0, -1, 0]])


def policy(env, rng):
    """Joint actions for the tables' current scenarios, with noise (some beyond [-1, 1])."""
    return HEADING[env.scenario_index] + rng.uniform(-0.4, 0.4, (env.num_envs, 4))


class LoopedTables:
    """The reference: each table stepped alone by its own N = 1 BatchSim."""

    def __init__(self, pool, scene, max_steps):
        self.pool, self.max_steps = pool, max_steps
        self.sims = [BatchSim(PackedScenes.from_scenarios([sc]), 1) for sc in pool]
        self.scene = list(scene)
        self.state = [self._start(s) for s in scene]
        self.steps = [0] * len(scene)

    def _start(self, s):
        state = np.zeros((1, 6))
        state[0, :3] = self.pool[s].table_init
        state[0, 2] %= 2 * math.pi
        return state

    def obs(self, i):
        return self.sims[self.scene[i]].observe(self.state[i], np.zeros(1, dtype=np.int64))[0]

    def step(self, i, action):
        r = self.sims[self.scene[i]].advance(
            self.state[i], action[None, :], np.zeros(1, dtype=np.int64)
        )
        self.state[i] = r.state.copy()
        self.steps[i] += 1
        code = int(r.outcome[0])
        terminated = code != geometry.NONE
        truncated = not terminated and self.steps[i] >= self.max_steps
        return (
            r.obs[0].copy(),
            float(r.reward[0]),
            terminated,
            truncated,
            code,
            float(r.interaction_force[0]),
        )

    def restart(self, i, s):
        self.scene[i], self.state[i], self.steps[i] = s, self._start(s), 0


def test_spaces_metadata_and_sampled_actions():
    env = TableCarryVectorEnv(5, map_set="train")
    assert env.metadata["autoreset_mode"] == AutoresetMode.NEXT_STEP
    assert env.num_envs == 5
    assert env.single_action_space.shape == (4,) and env.single_action_space.dtype == np.float32
    assert env.action_space == batch_space(env.single_action_space, 5)
    assert env.observation_space == batch_space(env.single_observation_space, 5)
    assert env.single_observation_space == TableCarryEnv().observation_space
    obs, info = env.reset(seed=0)
    assert obs.shape == (5, 9) and obs.dtype == np.float64 and env.observation_space.contains(obs)
    assert set(INFO_KEYS) <= set(info) and all(info[f"_{k}"].all() for k in INFO_KEYS)
    env.action_space.seed(0)
    for _ in range(30):
        obs, rewards, terms, truncs, info = env.step(env.action_space.sample())
        assert env.observation_space.contains(obs)
        assert rewards.shape == terms.shape == truncs.shape == (5,)
        assert rewards.dtype == np.float64 and terms.dtype == truncs.dtype == np.bool_
        assert info["table_pose"].shape == (5, 3) and info["robot_force"].shape == (5, 2)


def test_first_step_by_hand():
    env = TableCarryVectorEnv(2, scenarios=[OPEN])
    obs, info = env.reset(seed=0)
    assert obs[0].tolist() == [600.0, 300.0, 1.0, 0.0, 1000.0, 120.0, 600.0, 300.0, 0.0]
    assert info["step"].tolist() == [0, 0] and info["scenario"].tolist() == ["test/open"] * 2
    obs, rewards, *_, info = env.step(np.array([[1, 0, 1, 0], [2, 0, -1, 0]], dtype=np.float32))
    # Table 0: both push +x from rest: a = 100 / 2, x += a dt^2 / 2, vx = a dt, no turn.
    assert obs[0, 0] == pytest.approx(600.0 + 25.0 * DT**2) and obs[0, 8] == 0.0
    assert info["table_velocity"][0].tolist() == pytest.approx([50.0 * DT, 0.0, 0.0])
    # Table 1: the robot's 2 is clipped to 1: the pair pulls apart, nothing moves.
    assert info["robot_force"][1].tolist() == [50.0, 0.0]
    assert info["human_force"][1].tolist() == [-50.0, 0.0]
    assert info["interaction_force"].tolist() == pytest.approx([0.0, 100.0 * 156.0])
    assert info["table_pose"][1].tolist() == [600.0, 300.0, 0.0]
    assert rewards[1] == pytest.approx(geometry.shaped_reward(np.array([[600.0, 300.0]]), OPEN)[0])
    assert info["step"].tolist() == [1, 1]


def test_batched_equals_looped_single_tables_through_resets():
    n, max_steps = 8, 70
    env = TableCarryVectorEnv(n, scenarios=POOL, sampling="cycle", max_steps=max_steps)
    obs, _ = env.reset(seed=3)
    assert env.scenario_index.tolist() == [0, 1, 2, 3, 0, 1, 2, 3]
    ref = LoopedTables(POOL, env.scenario_index, max_steps)
    for i in range(n):
        np.testing.assert_array_equal(obs[i], ref.obs(i))
    rng = np.random.default_rng(0)
    ended = np.zeros(n, dtype=bool)
    ends, restarts = set(), 0
    for _ in range(170):
        actions = policy(env, rng)
        obs, rewards, terms, truncs, info = env.step(actions)
        for i in range(n):
            if ended[i]:  # next-step reset: the action is ignored, the new episode starts
                restarts += 1
                ref.restart(i, env.scenario_index[i])  # the env picked it; cycling is tested apart
                np.testing.assert_array_equal(obs[i], ref.obs(i))
                assert rewards[i] == 0.0 and not terms[i] and not truncs[i]
                assert info["step"][i] == 0 and info["scenario"][i] == POOL[ref.scene[i]].name
                assert info["interaction_force"][i] == 0.0 and not info["robot_force"][i].any()
                assert not info["success"][i] and info["collision"][i] is None
                continue
            r_obs, r_rew, r_term, r_trunc, code, f_int = ref.step(i, actions[i])
            np.testing.assert_array_equal(obs[i], r_obs)
            assert rewards[i] == r_rew and terms[i] == r_term and truncs[i] == r_trunc
            assert info["step"][i] == ref.steps[i] and info["interaction_force"][i] == f_int
            assert info["success"][i] == (code == geometry.SUCCESS)
            assert info["collision"][i] == (
                geometry.OUTCOME_NAMES[code] if code > geometry.SUCCESS else None
            )
            assert info["scenario"][i] == POOL[ref.scene[i]].name
            np.testing.assert_array_equal(info["table_pose"][i], ref.state[i][0, :3])
            if r_term or r_trunc:
                ends.add("truncated" if r_trunc else geometry.OUTCOME_NAMES[code])
        ended = terms | truncs
    assert ends == {"success", "obstacle", "wall", "truncated"} and restarts >= 8


def test_threaded_batch_equals_looped_single_tables():
    n = 600  # above geometry.PARALLEL_MIN_ROWS, so the threaded kernels run
    assert n >= geometry.PARALLEL_MIN_ROWS
    env = TableCarryVectorEnv(n, map_set="train")
    obs, _ = env.reset(seed=1)
    ref = LoopedTables(env.scenarios, env.scenario_index, env.max_steps)
    rng = np.random.default_rng(1)
    for _ in range(8):  # too few steps for any table to reach anything
        obs, rewards, terms, truncs, _ = env.step(rng.uniform(-1, 1, (n, 4)))
        assert not (terms | truncs).any()
    # Replay the same actions table by table.
    rng = np.random.default_rng(1)
    expected_obs = np.empty((n, 9))
    expected_rew = np.empty(n)
    for _ in range(8):
        actions = rng.uniform(-1, 1, (n, 4))
        for i in range(n):
            expected_obs[i], expected_rew[i], *_ = ref.step(i, actions[i])
    np.testing.assert_array_equal(obs, expected_obs)
    np.testing.assert_array_equal(rewards, expected_rew)


@pytest.mark.parametrize("k", range(len(POOL)))
def test_equals_gymnasium_sync_vector_env_of_single_envs(k):
    """Gymnasium's own SyncVectorEnv (NEXT_STEP) over TableCarryEnv is the reference for every
    output, infos and auto-resets included."""
    scenario, n = POOL[k], 3
    sync = SyncVectorEnv([lambda: TableCarryEnv(scenario=scenario, max_steps=60)] * n)
    env = TableCarryVectorEnv(n, scenarios=[scenario], max_steps=60)
    got, want = env.reset(seed=0), sync.reset(seed=0)
    rng = np.random.default_rng(k)
    ended = 0
    for _ in range(130):
        np.testing.assert_array_equal(got[0], want[0])  # observations
        info, ref_info = got[-1], want[-1]
        for key in INFO_KEYS:
            np.testing.assert_array_equal(info[key], ref_info[key], err_msg=key)
            np.testing.assert_array_equal(info[f"_{key}"], ref_info[f"_{key}"], err_msg=key)
        actions = (HEADING[k] + rng.uniform(-0.5, 0.5, (n, 4))).astype(np.float32)
        got, want = env.step(actions), sync.step(actions)
        for a, b in zip(got[1:4], want[1:4], strict=True):
            np.testing.assert_array_equal(a, b)
        ended += int(got[2].sum() + got[3].sum())
    assert ended >= n


def test_autoreset_exactly_the_finished_tables():
    env = TableCarryVectorEnv(4, scenarios=[OPEN, NEAR_GOAL], max_steps=5)
    env.reset(seed=0, options={"scenario_index": [0, 0, 1, 0]})
    push = np.zeros((4, 4))
    push[:, 1] = push[:, 3] = 1.0  # everyone pushes down the screen
    for _ in range(2):
        env.step(push)
    # Table 1 restarts now, so its step count lags the others' by 2.
    obs, info = env.reset(
        options={"reset_mask": np.array([False, True, False, False]), "scenario_index": [1]}
    )
    assert info["_step"].tolist() == [False, True, False, False] and info["step"][1] == 0
    assert obs[1, :2].tolist() == [300.0, 300.0]
    assert obs[0, 1] > 300.0  # not reset: still where two steps took it
    for _ in range(2):
        _, _, terms, truncs, info = env.step(push)
        assert not (terms | truncs).any()
    final_obs, _, terms, truncs, info = env.step(push)  # the others' 5th step
    assert truncs.tolist() == [True, False, True, True] and not terms.any()
    assert info["step"].tolist() == [5, 3, 5, 5]
    np.testing.assert_array_equal(final_obs[:, :2], info["table_pose"][:, :2])
    assert (final_obs[[0, 2, 3], 1] > 300.0).all()  # the final observations: moved, not reset
    obs, rewards, terms, truncs, info = env.step(push)  # restart of exactly tables 0, 2, 3
    assert info["step"].tolist() == [0, 4, 0, 0] and not (terms | truncs).any()
    assert rewards[[0, 2, 3]].tolist() == [0.0, 0.0, 0.0] and rewards[1] != 0.0
    for i in (0, 2, 3):
        scenario = env.scenarios[env.scenario_index[i]]
        np.testing.assert_array_equal(obs[i, :3], [*scenario.table_init[:2], 1.0])  # x, y, cos 0
        assert info["scenario"][i] == scenario.name and not info["human_force"][i].any()
    _, _, _, truncs, info = env.step(push)
    assert truncs.tolist() == [False, True, False, False]
    assert info["step"].tolist() == [1, 5, 1, 1]


def test_same_seed_same_trajectories_and_scenarios():
    def run(seed):
        env = TableCarryVectorEnv(16, map_set="train", max_steps=10)
        obs, _ = env.reset(seed=seed)
        rng = np.random.default_rng(0)
        scenes, observations = [env.scenario_index], [obs]
        for _ in range(25):  # two rounds of auto-resets draw new scenarios
            obs, *_ = env.step(rng.uniform(-1, 1, (16, 4)))
            scenes.append(env.scenario_index)
            observations.append(obs)
        return np.array(scenes), np.array(observations)

    scenes_a, obs_a = run(11)
    scenes_b, obs_b = run(11)
    np.testing.assert_array_equal(scenes_a, scenes_b)
    np.testing.assert_array_equal(obs_a, obs_b)
    assert not np.array_equal(run(12)[0], scenes_a)


def test_cycle_sampling_continues_through_resets():
    env = TableCarryVectorEnv(3, scenarios=POOL, sampling="cycle", max_steps=1)
    env.reset(seed=0)
    assert env.scenario_index.tolist() == [0, 1, 2]
    _, _, _, truncs, _ = env.step(np.zeros((3, 4)))  # all truncate ...
    assert truncs.all() and env.scenario_index.tolist() == [0, 1, 2]
    env.step(np.zeros((3, 4)))  # ... and restart with the next three of the cycle
    assert env.scenario_index.tolist() == [3, 0, 1]
    env.reset(seed=5)  # a seeded full reset restarts the cycle
    assert env.scenario_index.tolist() == [0, 1, 2]


def test_bad_input_raises():
    env = TableCarryVectorEnv(4, scenarios=[OPEN])
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.zeros((4, 4)))
    env.reset(seed=0)
    actions = np.zeros((4, 4))
    actions[3, 1] = np.nan
    with pytest.raises(ValueError, match=r"NaN or inf for table\(s\) \[3\]"):
        env.step(actions)
    with pytest.raises(ValueError, match=r"shape \(4, 4\).*got \(4, 2\)"):
        env.step(np.zeros((4, 2)))
    with pytest.raises(ValueError, match=r"shape \(4, 4\).*got \(16,\)"):
        env.step(np.zeros(16))
    with pytest.raises(ValueError, match="reset_mask"):
        env.reset(options={"reset_mask": np.zeros(4, dtype=bool)})
    with pytest.raises(ValueError, match="scenario_index"):
        env.reset(options={"scenario_index": [0, 0, 0, 1]})
    with pytest.raises(ValueError, match="unknown reset option"):
        env.reset(options={"scenario": OPEN})
    with pytest.raises(ValueError, match="num_envs"):
        TableCarryVectorEnv(0)
    with pytest.raises(ValueError, match="sampling"):
        TableCarryVectorEnv(2, sampling="shuffled")
    with pytest.raises(ValueError, match="render_mode"):
        TableCarryVectorEnv(2, render_mode="human")
    with pytest.raises(MapError, match="starts outside the window"):
        TableCarryVectorEnv(
            2,
            scenarios=[
                Scenario(
                    table_init=[20.0, 300.0, 0.0],
                    goal=[900.0, 300.0],
                    obstacles=[],
                    obstacle_sizes=[],
                )
            ],
        )


def test_works_under_gymnasium_vector_wrappers():
    env = RecordEpisodeStatistics(
        NormalizeObservation(TableCarryVectorEnv(3, scenarios=[OPEN], max_steps=4))
    )
    env.reset(seed=0)
    lengths = []
    for _ in range(10):  # 4 steps, a restart step, 4 steps, a restart step
        *_, info = env.step(np.zeros((3, 4)))
        if "episode" in info:
            lengths.append(info["episode"]["l"].tolist())
    assert lengths == [[4, 4, 4], [4, 4, 4]]
