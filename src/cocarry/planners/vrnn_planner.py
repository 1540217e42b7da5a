"""The paper's robot: a receding-horizon planner that samples team futures from the VRNN.

Every ``plan_every`` frames the planner

1. keeps the last H model steps of table motion encoded (:class:`~cocarry.models.motion.
   IncrementalState`, one recurrent step per frame, never re-encoded from scratch),
2. samples ``n_candidates`` futures of ``horizon_s`` seconds in one batched rollout; each
   candidate's latent draws are correlated along its horizon (``noise_correlation``, AR(1)
   rho = 0.9, see :meth:`~cocarry.models.motion.MotionModel.noise`), so a candidate keeps one
   "intent" for a while instead of averaging independent draws away: the candidates then
   spread over the ways the team might go, not around one mean path (measured below),
3. scores all of them in one vectorised pass: the environment's shaped reward summed along
   each future, minus ``collision_penalty`` for every step from the first one at which the
   table would touch an obstacle or a wall, plus ``goal_bonus`` for every step from the first
   one at which it would touch the goal (steps after either end of the episode do not earn
   reward), minus ``consistency`` times each candidate's mean distance (px) from the plan
   being tracked (:func:`plan_deviation`),
4. takes the best and tracks it: the waypoint ``lookahead_s`` ahead on the chosen future goes
   through the proportional controller to a team wrench, and the robot's share is the
   grasp-matrix allocation after subtracting the partner's force, sensed or estimated
   (:mod:`cocarry.planners.control`).

Why correlated draws. With the model's own independent draws the 64 futures of the shipped
model end within about 10 px of each other after 3 s; when that bundle heads for an obstacle
there is nothing else to choose. With rho = 0.9 they spread about 4x wider, and the best of them
lies closer to what the team really did. Against simulated people (sim-human, seed 0) on the
dataset's 15 unseen-map scenarios success went from 10/15 to 15/15 (the earlier checkpoint,
planning every third frame); with the shipped checkpoint and these defaults it is 15/15 there
and 38/40 on 40 sampled unseen configurations (seed 1).

Why replan every third frame. Replanning at every frame picks a fresh best among fresh
random candidates 30 times a second, so the plan the robot tracks keeps switching between ways
round an obstacle while its partner commits to one. On the 40 unseen configurations above
(earlier checkpoint), planning every frame succeeded 30/40, every third frame 36/40.

How fast it can be. The simulated person regulates the table's speed (it pushes less when
the table goes faster than it likes), so a robot cannot simply push the team faster; what it
adds is leading: it keeps pushing along its plan while the person hesitates, slows near an
obstacle or dithers between routes. Against ``follower``, an ideal follower that senses the
person's push and adds the same (``effort=match``) or full force the same way (``effort=full``),
the same people took 18.76 s and 17.13 s on the 40 sampled unseen configurations above (95 %
and 90 % success), and 18.34 s and 19.01 s on the dataset's unseen scenarios; this planner
16.28 s and 16.40 s; on 120 sampled unseen configurations (seed 1) 113/120 and 16.30 s (SD
1.9 s, so a 40-episode mean is only good to about 0.3 s). In cruise the team moves at 43.5
px/s, the person's own preferred speed, so what remains is path length: a run's completion
time grows by 0.029 s per px of path, and the paths exceed the shortest one taken in the same
configuration (by other people) by 33 px on average, about a second. A shortest-path terminal
value in the score (the distance to the goal round the obstacles, at 0.1 and 0.3 per px) made
it cut closer and argue with its partner about the way round: 35/40 both, 16.45 s and 16.78 s.
A straight-line progress term (0.15 per px of the candidate's approach to the goal) steered
into obstacles and round them: 110/120, 17.0 s. Priming the history with the table at rest
(so the first plans come from a full observation period, as in training) started faster but
failed more: 109/120, 16.13 s.

Why the heading error is capped (``heading_limit``, 0.35 rad). The best of 64 candidates is
often one that turns the table more than people do: a turn swings an end towards the goal
(touching the X with any part ends the episode) or away from an obstacle. With no cap the chosen
plans turned the table 0.52 rad over the 1.5 s lookahead on average (120 sampled unseen
configurations), the team then turned it 0.19 rad and the dataset's people 0.10 rad. At the
heading gain of 15 per rad the torque was most of the wrench (|Mz| 9-13 against |F| 5-9 from 0.1
to 1.5 s), so the robot's full-strength push went largely into turning a table its partner held
straight, and the team got going and travelled more slowly. Capping the error the controller
sees at 0.35 rad keeps small corrections as they were and stops extreme plans from taking over
the push: 112/120 and 15.74 s on those 120 configurations against 113/120 and 16.30 s uncapped
(paired over the 108 both completed: -0.51 s, SE 0.19), and 42/45 with 16.08 s against 42/45
with 16.56 s on the dataset's unseen scenarios (seeds 0-2). Charging the candidates for turning
instead (``rotation_penalty``, per rad turned, in the score) made the plans turn like people
(0.19 rad) and was as fast, but collided more in the dataset's tight scenarios: at 1 per rad
114/120 and 15.95 s, and 39/45 on the dataset's unseen scenarios; at 3 per rad 112/120, 15.68 s
and 11/15 with seed 0. The gains themselves are the best of those tried: a heading gain of 5 or
30 per rad instead of 15 gave 12/15 and 14/15 on the dataset's unseen scenarios.

Why a consistency cost (``consistency``, 0.1 per px). Each cycle draws fresh candidates, so the
best of them can lie on another way round an obstacle than the plan the robot is tracking, and
the robot would switch while its partner has committed to the first. Charging each candidate for
its mean distance from the rest of the tracked plan keeps the robot on one way round unless
another scores clearly better. With the heading limit, on the 120 sampled unseen configurations:
116/120 and 15.80 s against 112/120 and 15.74 s without it (paired over the 110 both completed:
-0.17 s, SE 0.14); on the dataset's unseen scenarios (seeds 0-2) 44/45 and 16.21 s against 42/45
and 16.08 s. At 0.03 per px: 41/45 and 16.02 s there.

Real time. With ``realtime=True`` (the ``vrnn`` partner) ``act`` never starts a planning cycle
that its measured cost says would end past ``budget_s`` (one 30 Hz frame by default) after
``act`` was entered: it keeps tracking the previous plan and counts the cycle as skipped. With
``realtime=False`` (``vrnn-offline``) it always plans, so the result depends only on the seed:
the mode for reproducible evaluation sweeps. Either way a cycle that took longer than the budget
is flagged ``late`` in :attr:`diagnostics`.

The planner is a partner (:mod:`cocarry.partners.protocol`) in either slot: in the human slot it
pushes the circle end. ``allocation="team"`` makes it allocate the wrench to both ends
(co-planning) and apply its own share, the counterpart of ``rrt-central``.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from cocarry.models.checkpoint import load_model
from cocarry.models.motion import MotionModel
from cocarry.sim import geometry
from cocarry.sim.scenario import Scenario

from .control import EndController, TeamController, wrap_to_pi
from .rrt import TRACKING_KP

FRAME = 1.0 / 30.0
_MODELS: dict[str | None, MotionModel] = {}


def shared_model(path: str | None = None) -> MotionModel:
    """Load a checkpoint once per process (planners in one sweep share the weights)."""
    if path not in _MODELS:
        _MODELS[path] = load_model(path)
    return _MODELS[path]


@dataclass
class PlannerConfig:
    """Settings of :class:`VRNNPlanner` (defaults: the paper's 64 candidates over 3 s)."""

    n_candidates: int = 64
    horizon_s: float = 3.0
    temperature: float = 1.0  # scale of the prior's noise: > 1 spreads the candidates wider
    noise_correlation: float = 0.9  # AR(1) rho of each candidate's latent draws along the horizon
    lookahead_s: float = 1.5
    plan_every: int = 3  # frames between planning cycles (tracking the plan in between)
    collision_penalty: float = 5.0
    goal_bonus: float = 5.0
    clearance_margin: float = 0.0  # px; steps closer than this to an obstacle or wall are penalised
    clearance_penalty: float = 1.0  # per step at contact (linear down to 0 at the margin)
    rotation_penalty: float = 0.0  # per rad the candidate turns the table (live steps)
    consistency: float = 0.1  # per px of mean distance from the plan being tracked (docstring)
    budget_s: float = FRAME
    realtime: bool = True
    allocation: str = "end"  # "end": own end only; "team": co-planning share
    partner_force: str = "estimate"
    normalize: str = "unit"  # force normalisation (cocarry.planners.control): "unit" or "saturate"
    kp: Any = TRACKING_KP
    heading_limit: float = 0.35  # rad: the waypoint's heading error is clipped to this (docstring)
    model: str | None = None  # checkpoint file or run directory; None = shipped default

    def __post_init__(self) -> None:
        if self.n_candidates < 1 or self.plan_every < 1:
            raise ValueError(f"n_candidates and plan_every must be >= 1, got {self.n_candidates}, {self.plan_every}")
        if not (self.horizon_s > 0 and self.lookahead_s >= 0 and self.budget_s > 0 and self.temperature > 0):
            raise ValueError("horizon_s, budget_s and temperature must be > 0 and lookahead_s >= 0")
        if not 0.0 <= self.noise_correlation <= 1.0:
            raise ValueError(f"noise_correlation must be in [0, 1], got {self.noise_correlation!r}")
        costs = {k: getattr(self, k) for k in ("clearance_margin", "clearance_penalty", "rotation_penalty",
                                               "consistency")}
        if any(v < 0 for v in costs.values()):
            raise ValueError(f"{', '.join(costs)} must be >= 0, got {costs}")
        if self.allocation not in ("end", "team"):
            raise ValueError(f"allocation must be 'end' or 'team', got {self.allocation!r}")


def score_candidates(
    futures: np.ndarray, scenario: Scenario | geometry.PackedScenes, collision_penalty: float, goal_bonus: float,
    clearance_margin: float = 0.0, clearance_penalty: float = 0.0, rotation_penalty: float = 0.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Scores (N,) of N futures (N, T, 3) and each future's outcome code at its end of
    episode (NONE if it neither collides nor reaches the goal).

    With ``clearance_margin`` > 0, every live step whose footprint comes closer than that many
    px to an obstacle or wall costs up to ``clearance_penalty`` (linearly: the full amount at
    contact, nothing at the margin). The partner never follows a plan exactly; a plan that
    grazes an obstacle leaves no room for its deviations."""
    n, t = futures.shape[:2]
    flat = futures.reshape(n * t, -1)
    # serial kernels: OpenMP threads left spinning by a parallel call would slow the next
    # rollout's threads by a quarter (24.6 against 18.2 ms for 64 x 90 on 2 cores)
    reward = geometry.shaped_reward(flat, scenario, parallel=False).reshape(n, t)
    if clearance_margin > 0.0 and clearance_penalty > 0.0:
        gap = geometry.clearance(flat, scenario, parallel=False).reshape(n, t)
        reward -= clearance_penalty * np.clip(1.0 - gap / clearance_margin, 0.0, 1.0)
    code = geometry.classify(flat, scenario, parallel=False).reshape(n, t)
    ended = code != geometry.NONE
    first = np.where(ended.any(axis=1), ended.argmax(axis=1), t)
    steps = np.arange(t)
    alive = steps[None, :] <= first[:, None]  # the step that ends the episode still counts
    end_code = np.where(first < t, code[np.arange(n), np.minimum(first, t - 1)], geometry.NONE)
    remaining = t - first
    if rotation_penalty > 0.0:
        turn = np.abs(wrap_to_pi(np.diff(futures[..., 2], axis=1, prepend=futures[:, :1, 2])))
        reward -= rotation_penalty * turn
    score = (reward * alive).sum(axis=1)
    score += np.where(end_code == geometry.SUCCESS, goal_bonus * remaining, 0.0)
    score -= np.where((end_code == geometry.OBSTACLE) | (end_code == geometry.WALL), collision_penalty * remaining, 0.0)
    return score, end_code


def plan_deviation(futures: np.ndarray, plan: np.ndarray, elapsed: int) -> np.ndarray:
    """Mean distance (px) of each future (N, T, 3) from the rest of ``plan`` (T, 3), the plan
    made ``elapsed`` model steps ago, over the steps both cover (0 if none)."""
    rest = plan[elapsed:, :2]
    n = min(len(rest), futures.shape[1])
    if n == 0:
        return np.zeros(len(futures))
    return np.hypot(*(futures[:, :n, :2] - rest[None, :n]).transpose(2, 0, 1)).mean(axis=1)


@dataclass
class Diagnostics:
    """What the last planning cycle did (for overlays, logs and benchmarks)."""

    cycles: int = 0
    skipped: int = 0
    late: int = 0
    plan_ms: float = 0.0
    candidates: np.ndarray | None = None
    scores: np.ndarray | None = None
    chosen: int = -1
    plan: np.ndarray | None = None
    history_ms: list[float] = field(default_factory=list)


class VRNNPlanner:
    """Receding-horizon VRNN planner as a partner (see the module docstring)."""

    name = "vrnn"

    def __init__(self, role: str, rng: np.random.Generator, config: PlannerConfig | None = None,
                 model: MotionModel | None = None) -> None:
        if role not in ("robot", "human"):
            raise ValueError(f"role must be 'robot' or 'human', got {role!r}")
        self.role, self.rng = role, rng
        self.config = config or PlannerConfig()
        self.model = model or shared_model(self.config.model)
        c = self.config
        if c.allocation == "team":
            self.controller: EndController | TeamController = TeamController(
                c.kp, c.normalize, heading_limit=c.heading_limit)
            self.wants_partner_force = False
        else:
            self.controller = EndController(role, c.kp, c.partner_force, c.normalize,
                                            heading_limit=c.heading_limit)
            self.wants_partner_force = self.controller.wants_partner_force
        k = self.model.frame_skip
        self.horizon = max(1, round(c.horizon_s / (FRAME * k)))
        self.lookahead_frames = max(1, round(c.lookahead_s / FRAME))
        self.diagnostics = Diagnostics()
        self._scenario: Scenario | None = None

    # -- protocol -----------------------------------------------------------------------

    def reset(self, scenario: dict) -> None:
        self._scenario = scenario if isinstance(scenario, Scenario) else Scenario.from_dict(scenario)
        self._packed = geometry.as_packed(self._scenario)
        self._state = self.model.incremental(self._scenario)
        self._plan: np.ndarray | None = None
        self._plan_frame = 0
        self._cycle_cost = 0.0
        self.diagnostics = Diagnostics()
        if hasattr(self.controller, "reset"):
            self.controller.reset()

    def act(self, obs: dict) -> np.ndarray:
        entered = time.perf_counter()
        if self._scenario is None:
            raise RuntimeError("VRNNPlanner.act called before reset(scenario)")
        frame = int(obs["step"])
        pose = np.asarray(obs["table_pose"], dtype=np.float64)
        self._state.observe(pose)
        if self._plan is None or frame - self._plan_frame >= self.config.plan_every:
            if self._plan is None or self._fits_budget(entered):
                self._plan_cycle(frame)
            else:
                self.diagnostics.skipped += 1
        action = self.controller.act(obs, self._waypoint(frame))
        if self.config.allocation == "team":  # co-planning: apply this end's share
            action = action[:2] if self.role == "robot" else action[2:]
        return action

    def _fits_budget(self, entered: float) -> bool:
        """Whether a cycle of the usual cost would still end within the budget."""
        if not self.config.realtime:
            return True
        return self._cycle_cost < self.config.budget_s - (time.perf_counter() - entered)

    # -- planning -----------------------------------------------------------------------

    def _plan_cycle(self, frame: int) -> None:
        start = time.perf_counter()
        c = self.config
        noise = self.model.noise(c.n_candidates, self.horizon, self.rng, correlation=c.noise_correlation)
        noise *= np.float32(c.temperature)
        futures = self._state.rollout(c.n_candidates, self.horizon, noise=noise)
        scores, _ = score_candidates(futures, self._packed, c.collision_penalty, c.goal_bonus,
                                     c.clearance_margin, c.clearance_penalty, c.rotation_penalty)
        if c.consistency > 0.0 and self._plan is not None:
            elapsed = (frame - self._plan_frame) // self.model.frame_skip
            scores -= c.consistency * plan_deviation(futures, self._plan, elapsed)
        best = int(np.argmax(scores))
        self._plan, self._plan_frame = futures[best], frame
        took = time.perf_counter() - start
        self._cycle_cost = took if self.diagnostics.cycles == 0 else 0.8 * self._cycle_cost + 0.2 * took
        d = self.diagnostics
        d.cycles += 1
        d.late += took > c.budget_s
        d.plan_ms = took * 1e3
        d.history_ms.append(d.plan_ms)
        d.candidates, d.scores, d.chosen, d.plan = futures, scores, best, self._plan

    def _waypoint(self, frame: int) -> np.ndarray:
        """The chosen future's pose ``lookahead`` frames after ``frame``."""
        k = self.model.frame_skip
        ahead = frame + self.lookahead_frames - self._plan_frame  # frames after the plan's start
        j = min(max(math.ceil(ahead / k) - 1, 0), len(self._plan) - 1)
        return self._plan[j]

    @property
    def last_plan(self) -> np.ndarray | None:
        """The plan being tracked (T, 3), recorded per step by the episode runner."""
        return self._plan


def _factory(realtime: bool):
    def factory(role: str, rng: np.random.Generator, **options: Any) -> VRNNPlanner:
        return VRNNPlanner(role, rng, PlannerConfig(**{"realtime": realtime, **options}))

    return factory


vrnn = _factory(realtime=True)
vrnn.__doc__ = "Factory for the built-in partner ``vrnn`` (real-time guard on)."
vrnn_offline = _factory(realtime=False)
vrnn_offline.__doc__ = "Factory for ``vrnn-offline``: plans every cycle whatever it costs (reproducible)."
