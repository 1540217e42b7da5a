"""The paper's robot: a receding-horizon planner that samples team futures from the VRNN.

Every ``plan_every`` frames the planner

1. keeps the last H model steps of table motion encoded (:class:`~cocarry.models.motion.
   IncrementalState`, one recurrent step per frame, never re-encoded from scratch),
2. samples ``n_candidates`` futures of ``horizon_s`` seconds in one batched rollout; each
   candidate's latent draws are correlated along its horizon (``noise_correlation``, AR(1)
   rho = 0.9, see :meth:`~cocarry.models.motion.MotionModel.noise`), so a candidate keeps one
   "intent" for a while instead of averaging independent draws away: the candidates then
   spread over the ways the team might go, not around one mean path (see the defaults below),
3. scores all of them in one vectorised pass: the environment's shaped reward summed along
   each future, minus ``collision_penalty`` for every step from the first one at which the
   table would touch an obstacle or a wall, plus ``goal_bonus`` for every step from the first
   one at which it would touch the goal (steps after either end of the episode do not earn
   reward), minus ``consistency`` times each candidate's mean distance (px) from the plan
   being tracked (:func:`plan_deviation`),
4. takes the best and tracks it: the waypoint ``lookahead_s`` ahead on the chosen future goes
   through the proportional controller to a team wrench, and the robot's share is the
   grasp-matrix allocation after subtracting the partner's force, sensed or estimated
   (:mod:`cocarry.planners.control`). How hard it pushes is ``pace``:

   - ``"lead"`` (the paper's planner): the whole wrench to the waypoint, normalised by
     ``normalize`` (``"unit"``: always full strength);
   - ``"model"``: the force and torque it takes to move the table at the chosen future's own
     velocity (its step ``pace_ahead_s`` after the next frame), closing the gap with time
     constant ``pace_tau_s`` (:meth:`~cocarry.planners.control.EndController.act_pace`), less
     the partner's share; at most full strength, less when the plan's pace needs less. The
     team then speeds up, slows and pauses as the sampled future does. ``pace_smooth_s`` > 0
     passes that target velocity through a first-order filter with that time constant, so a
     new plan (every ``plan_every`` frames) moves it gradually;
   - ``"person"`` (default): the direction of ``"lead"``, at a person's strength: ``effort``
     times the ratio of the chosen future's speed ``pace_ahead_s`` ahead to the table's speed
     now (at least :data:`PERSON_MIN_SPEED`), through a first-order filter with time constant
     ``effort_tau_s``, within [:data:`PERSON_MIN_STRENGTH`, 1]. The model's futures carry the
     team's present speed on, so the ratio says only whether the pair it learned from would
     speed up or slow down here; ``effort`` sets the level. Into that filter also goes a
     person's late feedback on its speed: ``speed_gain`` times the amount (px/s) by which the
     table's speed as read ``speed_delay_s`` ago falls short of the plan's (negative when the
     table was faster); acting on a late reading, it makes the team's speed wobble as a
     pair's does. Where the model is in doubt, the
     candidates' end points spreading wider than ``doubt_px`` (root-mean-square distance
     from their mean, px), as before a choice of side, the strength is scaled by
     ``doubt_px / spread``: the end holds back until the way is clearer. On top, the end has
     a person's timing (:class:`~cocarry.planners.human_timing.Hesitation`): a reaction time
     before its first push (``start_latency_s``) and brief idle spells (``hesitation_rate``
     per second, ``hesitation_s`` long on average), in which it pushes nothing.

Defaults and why (the measurements behind them: ``docs/experiments.md``, "VRNN planner
defaults"):

- ``noise_correlation`` 0.9: the model's own independent draws end within a few px of each
  other after 3 s; correlated draws spread the candidates over different ways round an
  obstacle, and the best of them lies closer to what people did.
- ``plan_every`` 3 frames: replanning every frame switches the tracked plan between ways round
  an obstacle while the partner commits to one.
- ``heading_limit`` 0.35 rad: the best of 64 candidates often turns the table far more than
  people do; the cap keeps small corrections and stops such plans from spending the push on
  turning.
- ``consistency`` 0.1 per px: keeps the robot on one way round an obstacle once it tracks it,
  unless another candidate scores clearly better.
- ``rotation_penalty`` 0 (off): charging turns made plans turn like people's but collided more
  in tight scenarios.
- ``pace`` ``"person"``: with either family of simulated people it succeeds at least as often
  as ``"lead"`` and moves far more like a pair of people (``docs/experiments.md``,
  2026-12-24, "the default pace"); ``"lead"`` stays for the paper's experiments.
- ``effort`` 0.8, ``effort_tau_s`` 0.3 s and ``doubt_px`` 30 (``pace="person"``): with the
  developers' simulated people and the shipped model these bring the team closest to the
  demonstrations' pace and variation (``docs/experiments.md``, 2026-12-24: ``doubt_px`` set
  again each time the model was fine-tuned, as its candidates' spread changed); the timing
  defaults are the demonstrations' own (:mod:`~cocarry.planners.human_timing`).
- ``speed_gain`` 0.02 per px/s (1.0 per 50 px/s) and ``speed_delay_s`` 0.25 s: the low end
  of the velocity-feedback gains of the developers' simulated people (1.0-2.2 per 50 px/s)
  and the middle of their reaction delays (0.15-0.35 s). Without it the team's speed changes
  more smoothly than a pair's, and that was what gave it away (``docs/experiments.md``,
  2026-12-25).

Real time (``realtime=True``, the ``vrnn`` partner). Planning runs apart from control: ``act``
records the pose, hands the history to a worker thread
(:class:`~cocarry.planners.background.PlanningThread`), which encodes it and plans, every
``plan_every`` frames, and tracks the
newest finished plan, aligned by its age (the frames since the history it was planned from), so
``act`` never waits for the worker. The costs of the first
calls (kernel loading, compilation caches) are paid when the planner is made, by cycles on a
warm-up scene (``warmup_ms`` in :meth:`VRNNPlanner.planning_stats`). When a cycle takes longer
than ``plan_every`` frames the next ones plan with fewer candidates and then a shorter horizon
(:data:`DEGRADE_LEVELS`; never shorter than ``lookahead_s + max_plan_age_s``), and climb back
when cycles are quick again, so fresh plans keep coming under load. A plan is never tracked
past its horizon or when older than ``max_plan_age_s``: while there is no usable plan (start-up,
a stall) the robot end complies with its partner's force, pushing the way and as hard as the
partner does (the ``follower`` partner's ``match``, from the sensed or estimated force), and
never against it. With ``realtime=False`` (``vrnn-offline``) ``act`` runs each cycle itself and
waits for it, so the result depends only on the seed: the mode for reproducible sweeps.

The planner is a partner (:mod:`cocarry.partners.protocol`) in either slot: in the human slot it
pushes the circle end. ``allocation="team"`` makes it allocate the wrench to both ends
(co-planning) and apply its own share, the counterpart of ``rrt-central``.
"""

from __future__ import annotations

import math
import time
import weakref
from collections import deque
from dataclasses import dataclass, fields, replace
from typing import Any, Literal

import numpy as np

from cocarry.models.checkpoint import load_model
from cocarry.models.motion import Context, IncrementalState, MotionModel
from cocarry.partners.protocol import observation
from cocarry.planners.background import CycleLog, PlanningThread
from cocarry.planners.control import (
    TRACKING_KP,
    EndController,
    ForceSource,
    Normalize,
    Role,
    TeamController,
    pose_error,
)
from cocarry.planners.human_timing import (
    SPELL_RATE,
    SPELL_S,
    START_LATENCY_S,
    Hesitation,
    check_timing,
)
from cocarry.planners.scoring import plan_deviation, score_candidates
from cocarry.sim import geometry
from cocarry.sim.scenario import Scenario

FRAME = 1.0 / 30.0
PACE_MODES = ("lead", "model", "person")
PERSON_MIN_SPEED = 10.0  # px/s: pace "person" divides by at least this table speed
PERSON_MIN_STRENGTH = 0.2  # pace "person": the weakest push while not idle (action units)
# Rungs of the degradation ladder: (share of n_candidates, share of the horizon between its
# floor, lookahead_s + max_plan_age_s, and horizon_s). Cost is about candidates x steps.
DEGRADE_LEVELS = ((1.0, 1.0), (0.75, 1.0), (0.5, 1.0), (0.5, 0.0), (0.25, 0.0))
MIN_CANDIDATES = 4
_MODELS: dict[str | None, MotionModel] = {}
_WARM: weakref.WeakSet[Any] = weakref.WeakSet()  # models warmed up in this process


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
    realtime: bool = (
        True  # plan on a worker thread (module docstring); False: act waits for each cycle
    )
    max_plan_age_s: float = (
        1.0  # real time: an older plan is not tracked (the robot complies instead)
    )
    degrade: bool = True  # real time: fewer candidates / a shorter horizon when cycles run late
    allocation: Literal["end", "team"] = "end"  # "end": own end only; "team": co-planning share
    partner_force: ForceSource = "estimate"  # "estimate" (from the motion) or "sensor"
    normalize: Normalize = "unit"  # force normalisation (cocarry.planners.control), pace "lead"
    pace: Literal["lead", "model", "person"] = "person"  # how hard to push: docstring, step 4
    pace_tau_s: float = 0.5  # pace "model": time constant of closing the gap to the plan's speed
    pace_ahead_s: float = 1.5  # pace "model": how far ahead on the plan its velocity is read
    pace_smooth_s: float = 0.0  # pace "model": first-order filter on the target velocity; 0 off
    effort: float = 0.8  # pace "person": strength at the model's pace [share of full strength]
    effort_tau_s: float = 0.3  # pace "person": time constant of the strength's filter [s]
    start_latency_s: float = START_LATENCY_S  # pace "person": mean reaction time [s]
    hesitation_rate: float = SPELL_RATE  # pace "person": idle spells per second [1/s]
    hesitation_s: float = SPELL_S  # pace "person": mean idle-spell length [s]
    doubt_px: float = 30.0  # pace "person": candidates' spread above which it holds back [px]
    speed_gain: float = 0.02  # pace "person": strength per px/s the late speed falls short
    speed_delay_s: float = 0.25  # pace "person": how late it reads the table's speed [s]
    kp: Any = TRACKING_KP
    heading_limit: float = 0.35  # rad: the waypoint's heading error is clipped to this (docstring)
    model: str | None = (
        None  # checkpoint file, run directory or shipped name ("paper"); None = shipped default
    )

    def __post_init__(self) -> None:
        for f in fields(self):  # options arrive as text from partner specs: say which is wrong
            value, default = getattr(self, f.name), f.default
            if isinstance(default, bool):
                ok = isinstance(value, bool)
            elif isinstance(default, (int, float)):
                ok = (
                    isinstance(value, (int, float))
                    and not isinstance(value, bool)
                    and math.isfinite(value)
                )
                ok = ok and (isinstance(value, int) or not isinstance(default, int))
            else:
                ok = True
            if not ok:
                kind = {bool: "true or false", int: "an integer"}.get(
                    type(default), "a finite number"
                )
                raise ValueError(f"VRNN planner option {f.name} must be {kind}, got {value!r}")
        if self.n_candidates < 1 or self.plan_every < 1:
            raise ValueError(
                "n_candidates and plan_every must be >= 1, "
                f"got {self.n_candidates}, {self.plan_every}"
            )
        if not (
            self.horizon_s > 0
            and self.lookahead_s >= 0
            and self.temperature > 0
            and self.max_plan_age_s > 0
        ):
            raise ValueError(
                "horizon_s, temperature and max_plan_age_s must be > 0 and lookahead_s >= 0"
            )
        if not 0.0 <= self.noise_correlation <= 1.0:
            raise ValueError(f"noise_correlation must be in [0, 1], got {self.noise_correlation!r}")
        costs = {
            k: getattr(self, k)
            for k in ("clearance_margin", "clearance_penalty", "rotation_penalty", "consistency")
        }
        if any(v < 0 for v in costs.values()):
            raise ValueError(f"{', '.join(costs)} must be >= 0, got {costs}")
        if self.allocation not in ("end", "team"):
            raise ValueError(f"allocation must be 'end' or 'team', got {self.allocation!r}")
        if self.pace not in PACE_MODES:
            raise ValueError(
                f"VRNN planner option pace must be one of {PACE_MODES}, got {self.pace!r}"
            )
        if not (self.pace_tau_s > 0 and self.pace_ahead_s >= 0 and self.pace_smooth_s >= 0):
            raise ValueError(
                f"pace_tau_s must be > 0 and pace_ahead_s, pace_smooth_s >= 0, "
                f"got {self.pace_tau_s!r}, {self.pace_ahead_s!r}, {self.pace_smooth_s!r}"
            )
        if not (0 < self.effort <= 1 and self.effort_tau_s > 0 and self.doubt_px > 0):
            raise ValueError(
                f"effort must be in (0, 1] and effort_tau_s, doubt_px > 0, "
                f"got {self.effort!r}, {self.effort_tau_s!r}, {self.doubt_px!r}"
            )
        if self.speed_gain < 0 or self.speed_delay_s < 0:
            raise ValueError(
                f"speed_gain and speed_delay_s must be >= 0, "
                f"got {self.speed_gain!r}, {self.speed_delay_s!r}"
            )
        check_timing(
            {k: getattr(self, k) for k in ("start_latency_s", "hesitation_rate", "hesitation_s")}
        )


@dataclass(frozen=True)
class _Request:
    """What one planning cycle needs, as a snapshot: the scene, the encoded history at
    ``frame``, the plan then tracked (for the consistency cost) and the ladder rung to plan at."""

    scenario: Scenario
    packed: geometry.PackedScenes
    frame: int
    history: _History
    tracked: np.ndarray | None
    tracked_frame: int
    level: int


@dataclass(frozen=True)
class _History:
    """The table's poses up to a frame and the encoder that takes them in. In real time the
    encoding runs on the planning thread (it is the only one to touch ``state``): ``act`` just
    appends poses, and a cycle first feeds ``state`` the ones it has not seen, up to ``seen``."""

    state: IncrementalState
    poses: list[np.ndarray]  # appended to by act; a cycle reads only the first ``seen``
    seen: int

    def context(self) -> Context:
        """The encoding of the first ``seen`` poses (catching the encoder up first)."""
        for pose in self.poses[self.state.frames_seen : self.seen]:
            self.state.observe(pose)
        return self.state.context


@dataclass(frozen=True)
class _Cycle:
    """One cycle's outcome: every candidate, its score, the chosen one and the rung."""

    candidates: np.ndarray
    scores: np.ndarray
    chosen: int
    level: int

    @property
    def plan(self) -> np.ndarray:
        return self.candidates[self.chosen]


@dataclass
class Diagnostics(CycleLog):
    """What the planner has done this episode (:class:`~cocarry.planners.background.CycleLog`;
    a cycle is late when longer than ``plan_every`` frames), and its last cycle's candidates."""

    degraded: int = 0  # cycles planned below the top rung
    level: int = 0  # rung of the last cycle
    candidates: np.ndarray | None = None
    scores: np.ndarray | None = None
    chosen: int = -1
    plan: np.ndarray | None = None


class VRNNPlanner:
    """Receding-horizon VRNN planner as a partner (see the module docstring)."""

    name = "vrnn"

    def __init__(
        self,
        role: str,
        rng: np.random.Generator,
        config: PlannerConfig | None = None,
        model: MotionModel | None = None,
    ) -> None:
        if role not in ("robot", "human"):
            raise ValueError(f"role must be 'robot' or 'human', got {role!r}")
        self.role: Role = "robot" if role == "robot" else "human"
        self.rng = rng
        self.config = config or PlannerConfig()
        self.model = model or shared_model(self.config.model)
        c = self.config
        if c.allocation == "team":
            self.controller: EndController | TeamController = TeamController(
                c.kp, c.normalize, heading_limit=c.heading_limit
            )
            self.wants_partner_force = False
        else:
            self.controller = EndController(
                self.role, c.kp, c.partner_force, c.normalize, heading_limit=c.heading_limit
            )
            self.wants_partner_force = self.controller.wants_partner_force
        k = self.model.frame_skip
        self.horizon = max(1, round(c.horizon_s / (FRAME * k)))
        self.lookahead_frames = max(1, round(c.lookahead_s / FRAME))
        self.speed_delay_frames = round(c.speed_delay_s / FRAME)
        self.max_age_frames = max(1, round(c.max_plan_age_s / FRAME))
        floor = min(self.horizon, math.ceil((self.lookahead_frames + self.max_age_frames) / k))
        self.levels = [
            (
                max(min(MIN_CANDIDATES, c.n_candidates), round(share_n * c.n_candidates)),
                max(floor, round(floor + share_h * (self.horizon - floor))),
            )
            for share_n, share_h in (DEGRADE_LEVELS if c.degrade else DEGRADE_LEVELS[:1])
        ]
        self.diagnostics = Diagnostics()
        # pace "person": its own stream, so the candidates' noise is the same with or without it
        self.hesitation = (
            Hesitation(rng.spawn(1)[0], c.start_latency_s, c.hesitation_rate, c.hesitation_s, FRAME)
            if c.pace == "person"
            else None
        )
        self._scenario: Scenario | None = None
        self._worker: PlanningThread[_Cycle] | None = None
        self.warmup_ms = 0.0
        if c.realtime:
            self.warmup_ms = 1e3 * _warm_up(self)
            self._worker = PlanningThread(self._run_cycle, name=f"cocarry-vrnn-{role}")

    # -- protocol -----------------------------------------------------------------------

    def reset(self, scenario: dict) -> None:
        self._scenario = (
            scenario if isinstance(scenario, Scenario) else Scenario.from_dict(scenario)
        )
        self._packed = geometry.as_packed(self._scenario)
        self._state = self.model.incremental(self._scenario)
        self._poses: list[np.ndarray] = []  # every pose of the episode, in frame order
        self._plan: np.ndarray | None = None
        self._plan_frame = 0
        self._pace_target: np.ndarray | None = None  # pace "model": the filtered target
        self._strength: float | None = None  # pace "person": the filtered strength
        # pace "person": the table's speeds it read, the oldest the one it acts on
        self._speeds: deque[float] = deque(maxlen=self.speed_delay_frames + 1)
        self._spread = 0.0  # px: the tracked cycle's candidates' spread at their horizon
        if self.hesitation is not None:
            self.hesitation.reset()
        self._requested = -self.config.plan_every  # frame of the last request to the worker
        self._adopted = -1  # request frame of the last plan taken from the worker
        self._level = 0
        self.diagnostics = Diagnostics()
        if self._worker is not None:
            self._worker.reset()
        if hasattr(self.controller, "reset"):
            self.controller.reset()

    def act(self, obs: dict) -> np.ndarray:
        if self._scenario is None:
            raise RuntimeError("VRNNPlanner.act called before reset(scenario)")
        frame = int(obs["step"])
        pose = np.array(obs["table_pose"], dtype=np.float64)
        if not np.isfinite(pose).all() or pose.shape != (3,):
            raise ValueError(
                f"VRNNPlanner: table_pose must be 3 finite numbers, got {obs['table_pose']!r}"
            )
        self._poses.append(pose)
        if not self.config.realtime:
            if self._plan is None or frame - self._plan_frame >= self.config.plan_every:
                start = time.perf_counter()
                cycle = self._run_cycle(self._request(frame))
                self._adopt(frame, cycle, time.perf_counter() - start)
        elif self._worker is None:
            raise RuntimeError("VRNNPlanner.act called after close()")
        else:
            finished = self._worker.latest()
            if finished is not None and finished.frame > self._adopted:
                self._adopt(finished.frame, finished.result, finished.seconds)
        waypoint = self._waypoint(frame)
        if waypoint is None:
            self.diagnostics.fallback_frames += 1
            action = self._comply(obs)
        else:
            pace = self.config.pace
            velocity = self._plan_velocity(frame) if pace != "lead" else None
            if pace == "model" and velocity is not None:
                velocity = self._smooth_pace(velocity)
                action = self.controller.act_pace(obs, velocity, self.config.pace_tau_s)
            else:
                action = self.controller.act(obs, waypoint)
            if self.config.allocation == "team":  # co-planning: apply this end's share
                action = action[:2] if self.role == "robot" else action[2:]
            if pace == "person" and velocity is not None:
                action = self._person_push(obs, action, velocity)
        if self.hesitation is not None and self.hesitation.idle():
            action = np.zeros(2)
        # the request goes out last: the woken worker then takes the GIL after the action is made
        if self._worker is not None and frame - self._requested >= self.config.plan_every:
            self._worker.submit(frame, self._request(frame))
            self._requested = frame
        return action

    @property
    def realtime(self) -> bool:
        """Whether it plans on its own thread (episodes then run on the real-time clock)."""
        return self.config.realtime

    def close(self) -> None:
        """Stop the planning thread (real time); the planner cannot act afterwards."""
        worker, self._worker = self._worker, None
        if worker is not None:
            worker.close()

    # -- planning -----------------------------------------------------------------------

    def _request(self, frame: int) -> _Request:
        if self._scenario is None:  # act checks first; this narrows the type
            raise RuntimeError("VRNNPlanner: a planning request before reset(scenario)")
        history = _History(self._state, self._poses, len(self._poses))
        return _Request(
            self._scenario, self._packed, frame, history, self._plan, self._plan_frame, self._level
        )

    def _run_cycle(self, request: _Request) -> _Cycle:
        """One planning cycle (on the worker thread in real time): sample, score, choose."""
        c = self.config
        n, horizon = self.levels[request.level]
        noise = self.model.noise(n, horizon, self.rng, correlation=c.noise_correlation)
        noise *= np.float32(c.temperature)
        futures = self.model.rollout_from(
            request.history.context(), request.scenario, n, horizon, noise=noise
        )
        scores, _ = score_candidates(
            futures,
            request.packed,
            c.collision_penalty,
            c.goal_bonus,
            c.clearance_margin,
            c.clearance_penalty,
            c.rotation_penalty,
        )
        if c.consistency > 0.0 and request.tracked is not None:
            elapsed = (request.frame - request.tracked_frame) // self.model.frame_skip
            scores -= c.consistency * plan_deviation(futures, request.tracked, elapsed)
        return _Cycle(futures, scores, int(np.argmax(scores)), request.level)

    def _adopt(self, frame: int, cycle: _Cycle, seconds: float) -> None:
        """Track ``cycle``'s plan, planned from the history at ``frame``; move along the ladder."""
        self._plan, self._plan_frame, self._adopted = cycle.plan, frame, frame
        if self.config.pace == "person":  # the doubt rule reads it (module docstring, step 4)
            ends = cycle.candidates[:, -1, :2]
            self._spread = float(np.sqrt(ends.var(axis=0).sum()))
        period = self.config.plan_every * FRAME
        if self.config.realtime and len(self.levels) > 1:
            cost = [n * h for n, h in self.levels]
            if seconds > period and cycle.level + 1 < len(self.levels):
                self._level = cycle.level + 1
            elif (
                cycle.level > 0
                and seconds * cost[cycle.level - 1] / cost[cycle.level] < 0.6 * period
            ):
                self._level = cycle.level - 1
            else:
                self._level = cycle.level
        d = self.diagnostics
        d.record(seconds, period)
        d.degraded += cycle.level > 0
        d.level = cycle.level
        d.candidates, d.scores, d.chosen, d.plan = (
            cycle.candidates,
            cycle.scores,
            cycle.chosen,
            cycle.plan,
        )

    def _waypoint(self, frame: int) -> np.ndarray | None:
        """The tracked plan's pose ``lookahead`` frames after ``frame``, or None when there is
        no plan, the waypoint lies past the plan's horizon, or (real time) the plan is older
        than ``max_plan_age_s``."""
        if self._plan is None:
            return None
        age = frame - self._plan_frame
        if self.config.realtime:
            self.diagnostics.plan_age_frames.append(age)
            if age > self.max_age_frames:
                return None
        j = max(math.ceil((age + self.lookahead_frames) / self.model.frame_skip) - 1, 0)
        return self._plan[j] if j < len(self._plan) else None

    def _plan_velocity(self, frame: int) -> np.ndarray | None:
        """The tracked plan's velocity [vx, vy, omega] (px/s, px/s, rad/s) ``pace_ahead_s``
        after the frame after ``frame``: the difference of the two plan steps around that
        moment (the first two while it lies before the plan's second step, the last two past
        its horizon), or None when there is no plan."""
        if self._plan is None or len(self._plan) < 2:
            return None
        k = self.model.frame_skip
        ahead = round(self.config.pace_ahead_s / FRAME)
        # the first plan step at or after that moment
        after = math.ceil((frame - self._plan_frame + 1 + ahead) / k) - 1
        after = min(after, len(self._plan) - 1)
        after = max(after, 1)
        delta = pose_error(self._plan[after - 1], self._plan[after])  # the heading wrapped
        return delta / (k * FRAME)

    def _smooth_pace(self, velocity: np.ndarray) -> np.ndarray:
        """``velocity`` through a first-order filter with time constant ``pace_smooth_s``
        (0: unchanged), so a plan switch moves the target gradually."""
        s = self.config.pace_smooth_s
        if s <= 0:
            return velocity
        if self._pace_target is None:
            self._pace_target = velocity.copy()
        else:
            self._pace_target = self._pace_target + min(1.0, FRAME / s) * (
                velocity - self._pace_target
            )
        return self._pace_target

    def _person_push(self, obs: dict, action: np.ndarray, velocity: np.ndarray) -> np.ndarray:
        """Pace "person": ``action``'s direction at a person's strength (module docstring,
        step 4); the hesitation is applied in :meth:`act`."""
        c = self.config
        speed = float(np.hypot(*np.asarray(obs["table_velocity"], dtype=np.float64)[:2]))
        self._speeds.append(speed)
        plan_speed = float(np.hypot(velocity[0], velocity[1]))
        target = c.effort * plan_speed / max(speed, PERSON_MIN_SPEED)
        target += c.speed_gain * (plan_speed - self._speeds[0])
        if self._strength is None:
            self._strength = target
        else:
            self._strength += min(1.0, FRAME / c.effort_tau_s) * (target - self._strength)
        norm = float(np.hypot(action[0], action[1]))
        if norm < 1e-9:
            return action
        strength = self._strength * min(1.0, c.doubt_px / max(self._spread, 1e-9))
        return action / norm * min(1.0, max(PERSON_MIN_STRENGTH, strength))

    def _comply(self, obs: dict) -> np.ndarray:
        """The fallback: push the way and as hard as the partner does (own end), or hold
        still (co-planning, which has no partner to follow)."""
        if isinstance(self.controller, EndController):
            return self.controller.comply(obs)
        return np.zeros(2)

    @property
    def last_plan(self) -> np.ndarray | None:
        """The plan being tracked (T, 3), recorded per step by the episode runner."""
        return self._plan

    def planning_stats(self) -> dict[str, Any]:
        """This episode's planning (:meth:`~cocarry.planners.background.CycleLog.summary`)."""
        d = self.diagnostics
        return d.summary(
            self.config.realtime,
            len(self._poses) if self._scenario is not None else 1,
            FRAME,
            warmup_ms=self.warmup_ms,
            degraded_cycles=d.degraded,
        )


def _warm_up(planner: VRNNPlanner) -> float:
    """Run the planner's cycles once at every rung on a scene of its own (first calls of the
    kernels, caches), once per model and process; returns the seconds it took (0 when done)."""
    if planner.model in _WARM:
        return 0.0
    start = time.perf_counter()
    scene = Scenario(
        table_init=np.array([300.0, 300.0, 0.0]),
        goal=np.array([900.0, 300.0]),
        obstacles=np.array([[600.0, 200.0]]),
        obstacle_sizes=np.array([[40.0, 40.0]]),
        name="warm-up",
    )
    probe = VRNNPlanner(
        planner.role,
        np.random.default_rng(0),
        replace(planner.config, realtime=False),
        planner.model,
    )
    probe.reset(scene.to_dict())
    still = np.zeros(2)
    for frame in range(3):
        probe.act(
            observation(
                frame * FRAME,
                frame,
                np.array([300.0 + frame, 300.0, 0.0, 30.0, 0.0, 0.0]),
                still,
                still,
            )
        )
    for level in range(1, len(probe.levels)):
        probe._run_cycle(replace(probe._request(2), level=level))
    _WARM.add(planner.model)
    return time.perf_counter() - start


def _factory(realtime: bool):
    def factory(role: str, rng: np.random.Generator, **options: Any) -> VRNNPlanner:
        return VRNNPlanner(role, rng, PlannerConfig(**{"realtime": realtime, **options}))

    return factory


vrnn = _factory(realtime=True)
vrnn.__doc__ = "Factory for the built-in partner ``vrnn`` (plans on a worker thread, real time)."
vrnn_offline = _factory(realtime=False)
vrnn_offline.__doc__ = "Factory for ``vrnn-offline``: ``act`` waits for every cycle (reproducible)."
