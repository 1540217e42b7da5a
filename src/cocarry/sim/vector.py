"""N independent tables as one Gymnasium 1.x vector env, stepped by a single BatchSim call.

Each sub-environment is exactly one :class:`~cocarry.sim.table_carry.TableCarryEnv`: same joint
action ``[robot_fx, robot_fy, human_fx, human_fy]``, 9-value observation, reward, termination
(success or collision) and truncation (``max_steps``), and the same info keys, here as arrays
with one row per table. All tables advance together in one compiled call; the Python work per
step is a fixed number of numpy operations, whatever ``num_envs`` is.

Scenes. Every scenario a table may use is packed once at construction: all configurations of
the map set, or the ``scenarios`` given. Tables index into that pool (``scenario_index``), so
an auto-reset only rewrites a few rows and never repacks anything.

Auto-reset: ``AutoresetMode.SAME_STEP``. A table that terminates or truncates is reset within
the same ``step`` call: the returned observation and top-level info rows are those of its new
episode (step 0, zero forces), while its last observation and info are under
``infos["final_obs"]`` (an object array holding the (9,) observation for finished tables and
None elsewhere) and ``infos["final_info"]`` (the info arrays of the finished step), each with
its ``_final_obs`` / ``_final_info`` mask, as Gymnasium's ``SyncVectorEnv`` gives them in that
mode. ``rewards``, ``terminations`` and ``truncations`` describe the finished step.

New episodes draw their scenario from the pool with the env's seeded ``np_random``:
``sampling="uniform"`` (like ``MapSet.sample``) or ``"cycle"`` (pool order; a full reset gives
table i scenario ``i % len(pool)``, handy for evaluating every configuration once).

Info arrays (Gymnasium's dict-of-arrays form; every ``_key`` mask is one shared read-only
array): ``table_pose`` (N, 3), ``table_velocity`` (N, 3), ``success`` (N,) bool, ``collision``
(N,) object (None, "obstacle" or "wall"), ``interaction_force`` (N,), ``robot_force`` and
``human_force`` (N, 2) (clipped, scaled), ``step`` (N,) int and ``scenario`` (N,) object (names).
"""

from __future__ import annotations

import math
from typing import Any, Sequence

import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from . import geometry
from .batch import OBS_DIM, BatchSim
from .dynamics import ACTION_DIM, STATE_DIM
from .maps import MapSet, get_map_set, validate_scenario
from .params import DEFAULT_PARAMS, TableParams
from .scenario import Scenario
from .table_carry import MAX_STEPS, coerce_scenario, observation_space

SAMPLING_MODES = ("uniform", "cycle")
INFO_KEYS = ("table_pose", "table_velocity", "success", "collision", "interaction_force",
             "robot_force", "human_force", "step", "scenario")

# Outcome code -> the info's "collision" value.
_COLLISION = np.array(
    [geometry.OUTCOME_NAMES[c] if c in (geometry.OBSTACLE, geometry.WALL) else None
     for c in range(max(geometry.OUTCOME_NAMES) + 1)],
    dtype=object,
)


def _collision_names(outcome: np.ndarray) -> np.ndarray:
    """The "collision" info column; only the few colliding rows are looked up (a new object
    array is already all None, and indexing one row by row is what costs)."""
    names = np.empty(len(outcome), dtype=object)
    hit = np.flatnonzero((outcome == geometry.OBSTACLE) | (outcome == geometry.WALL))
    names[hit] = _COLLISION[outcome[hit]]
    return names


def _scenario_pool(map_set: str | MapSet, scenarios: Any) -> list[Scenario]:
    """The scenarios tables may use: the given ones (checked) or every map-set configuration
    (already checked when the set was loaded)."""
    if scenarios is None:
        ms = map_set if isinstance(map_set, MapSet) else get_map_set(map_set)
        return ms.enumerate()
    items = [scenarios] if isinstance(scenarios, (Scenario, dict)) else list(scenarios)
    if not items:
        raise ValueError("scenarios must hold at least one scenario")
    pool = [coerce_scenario(s) for s in items]
    for sc in pool:
        validate_scenario(sc)
    return pool


class TableCarryVectorEnv(VectorEnv):
    """``num_envs`` tables in lockstep with same-step auto-reset (see the module docstring).

    Args:
        num_envs: number of tables N.
        map_set: built-in set name, map file path or :class:`MapSet` to draw scenarios from.
        scenarios: a Scenario (or its dict) or a sequence of them to use instead of the map set.
        sampling: how new episodes pick a scenario: "uniform" or "cycle".
        params, max_steps, interaction_penalty: as for ``TableCarryEnv``.
        render_mode: must be None (this env does not render; use ``TableCarryEnv``).
    """

    metadata = {"autoreset_mode": AutoresetMode.SAME_STEP, "render_modes": []}

    def __init__(
        self,
        num_envs: int,
        map_set: str | MapSet = "train",
        scenarios: Scenario | dict | Sequence[Scenario | dict] | None = None,
        sampling: str = "uniform",
        params: TableParams = DEFAULT_PARAMS,
        max_steps: int = MAX_STEPS,
        interaction_penalty: float = 0.0,
        render_mode: str | None = None,
    ) -> None:
        if isinstance(num_envs, bool) or int(num_envs) != num_envs or num_envs < 1:
            raise ValueError(f"num_envs must be an integer >= 1, got {num_envs!r}")
        if sampling not in SAMPLING_MODES:
            raise ValueError(f"sampling must be one of {SAMPLING_MODES}, got {sampling!r}")
        if int(max_steps) != max_steps or max_steps < 1:
            raise ValueError(f"max_steps must be an integer >= 1, got {max_steps!r}")
        if render_mode is not None:
            raise ValueError(f"TableCarryVectorEnv does not render; render_mode must be None, "
                             f"got {render_mode!r}")
        self.num_envs = int(num_envs)
        self.sampling = sampling
        self.params = params
        self.max_steps = int(max_steps)
        self.render_mode = None

        self.scenarios: list[Scenario] = _scenario_pool(map_set, scenarios)
        packed = geometry.PackedScenes.from_scenarios(self.scenarios)
        self._init_pose = np.stack([sc.table_init for sc in self.scenarios])
        self._init_pose[:, 2] %= 2.0 * math.pi
        self._names = np.array([sc.name for sc in self.scenarios], dtype=object)
        self._sim = BatchSim(packed, self.num_envs, params, interaction_penalty)

        self.single_observation_space = observation_space(packed.window)
        self.single_action_space = spaces.Box(-1.0, 1.0, (ACTION_DIM,), dtype=np.float32)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)

        n = self.num_envs
        self._state = np.zeros((n, STATE_DIM))
        self._scene = np.zeros(n, dtype=np.int64)
        self._scene_name = np.empty(n, dtype=object)  # names of the current scenarios
        self._steps = np.zeros(n, dtype=np.int64)
        self._next_scenario = 0  # the "cycle" sampler's position in the pool
        self._started = False
        self._all_rows = np.ones(n, dtype=bool)
        self._all_rows.setflags(write=False)

    @property
    def scenario_index(self) -> np.ndarray:
        """(N,) index into :attr:`scenarios` of each table's current scenario (a copy)."""
        return self._scene.copy()

    # -- episodes ---------------------------------------------------------------------------

    def _draw(self, k: int) -> np.ndarray:
        """Pool indices for k new episodes."""
        pool = len(self.scenarios)
        if self.sampling == "uniform":
            return self.np_random.integers(pool, size=k)
        idx = (self._next_scenario + np.arange(k)) % pool
        self._next_scenario = int(idx[-1] + 1) % pool
        return idx

    def _start(self, rows: np.ndarray, scene: np.ndarray) -> None:
        """Put tables ``rows`` at the start of scenario ``scene`` (pool indices), at rest."""
        self._scene[rows] = scene
        self._scene_name[rows] = self._names[scene]
        self._state[rows] = 0.0
        self._state[rows, :3] = self._init_pose[scene]
        self._steps[rows] = 0

    def _info(self, rows: Any, outcome: np.ndarray, f_int: np.ndarray, action: np.ndarray) -> dict[str, np.ndarray]:
        """Info arrays (no masks) for tables ``rows`` (a slice or indices) after a step with
        the given outcome codes, interaction forces and joint actions."""
        state = np.array(self._state[rows])
        forces = np.clip(action, -1.0, 1.0) * self.params.force_scale
        return {
            "table_pose": state[:, :3],
            "table_velocity": state[:, 3:],
            "success": outcome == geometry.SUCCESS,
            "collision": _collision_names(outcome),
            "interaction_force": np.array(f_int, dtype=np.float64),
            "robot_force": forces[:, :2],
            "human_force": forces[:, 2:],
            "step": np.array(self._steps[rows]),
            "scenario": self._scene_name[rows].copy(),
        }

    def _reset_info(self, rows: Any, k: int) -> dict[str, np.ndarray]:
        return self._info(rows, np.zeros(k, dtype=np.int8), np.zeros(k), np.zeros((k, ACTION_DIM)))

    @staticmethod
    def _with_masks(info: dict[str, Any], mask: np.ndarray) -> dict[str, Any]:
        info.update({f"_{key}": mask for key in INFO_KEYS})
        return info

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Start new episodes for all tables, or only for ``options["reset_mask"]`` ((N,) bool).

        ``options["scenario_index"]``: pool indices for the tables being reset (one per reset
        table) instead of drawing them. ``seed`` re-seeds ``np_random`` (and restarts the
        "cycle" order). Infos hold the reset tables' rows, marked by the ``_key`` masks.
        """
        super().reset(seed=seed)
        options = dict(options or {})
        mask = options.pop("reset_mask", None)
        chosen = options.pop("scenario_index", None)
        if options:
            raise ValueError(f"unknown reset option(s) {sorted(options)}; "
                             f"allowed: 'reset_mask', 'scenario_index'")
        if mask is None:
            mask = self._all_rows
            if seed is not None:
                self._next_scenario = 0
        else:
            mask = np.asarray(mask)
            if mask.dtype != np.bool_ or mask.shape != (self.num_envs,) or not mask.any():
                raise ValueError(f"reset_mask must be a ({self.num_envs},) bool array with at "
                                 f"least one True, got {mask.dtype} {mask.shape}")
            if not self._started and not mask.all():
                raise RuntimeError("the first reset() must reset every table (no reset_mask)")
        rows = np.flatnonzero(mask)
        if chosen is None:
            scene = self._draw(len(rows))
        else:
            scene = np.asarray(chosen)
            if (scene.shape != rows.shape or not np.issubdtype(scene.dtype, np.integer)
                    or scene.min() < 0 or scene.max() >= len(self.scenarios)):
                raise ValueError(f"scenario_index must hold {len(rows)} integers in "
                                 f"[0, {len(self.scenarios)}), got {scene.tolist()}")
        self._start(rows, scene)
        self._started = True
        info = self._reset_info(slice(None), self.num_envs)
        if not mask.all():
            mask = mask.copy()
            mask.setflags(write=False)
        return self._sim.observe(self._state, self._scene), self._with_masks(info, mask)

    # -- stepping ---------------------------------------------------------------------------

    def _check_actions(self, actions: Any) -> np.ndarray:
        a = np.asarray(actions, dtype=np.float64)
        if a.shape != (self.num_envs, ACTION_DIM):
            raise ValueError(
                f"actions must have shape ({self.num_envs}, {ACTION_DIM}): one row "
                f"[robot_fx, robot_fy, human_fx, human_fy] per table, got {a.shape}"
            )
        finite = np.isfinite(a)
        if not finite.all():
            bad = np.flatnonzero(~finite.all(axis=1))
            raise ValueError(f"actions contain NaN or inf for table(s) {bad[:10].tolist()}"
                             + (" ..." if len(bad) > 10 else ""))
        return a

    def step(
        self, actions: Any
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        """Advance every table by one step; finished tables restart in the same call."""
        if not self._started:
            raise RuntimeError("call reset() before step()")
        a = self._check_actions(actions)
        r = self._sim.advance(self._state, a, self._scene)
        self._state[:] = r.state
        self._steps += 1
        obs = r.obs.copy()
        rewards = r.reward.copy()
        terminated = r.outcome != geometry.NONE
        truncated = self._steps >= self.max_steps
        truncated &= ~terminated
        info = self._with_masks(self._info(slice(None), r.outcome, r.interaction_force, a), self._all_rows)
        done = terminated | truncated
        if done.any():
            self._autoreset(done, obs, info)
        return obs, rewards, terminated, truncated, info

    def _autoreset(self, done: np.ndarray, obs: np.ndarray, info: dict[str, Any]) -> None:
        """Move the finished rows' observation and info to ``final_obs`` / ``final_info`` and
        overwrite them (in place) with those of fresh episodes."""
        rows = np.flatnonzero(done)
        done.setflags(write=False)  # shared by the masks below (terminations are other arrays)
        final_obs = np.empty(self.num_envs, dtype=object)  # object arrays start as None
        for i in rows:
            final_obs[i] = obs[i].copy()
        final_info = {}
        for key in INFO_KEYS:
            value = info[key]
            kept = np.empty_like(value) if value.dtype == object else np.zeros_like(value)
            kept[rows] = value[rows]
            final_info[key] = kept
        self._start(rows, self._draw(len(rows)))
        obs[rows] = self._sim.observe(self._state[rows], self._scene[rows])
        for key, value in self._reset_info(rows, len(rows)).items():
            info[key][rows] = value
        info.update(
            final_obs=final_obs, _final_obs=done,
            final_info=self._with_masks(final_info, done), _final_info=done,
        )
