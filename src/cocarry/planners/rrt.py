"""RRT partners: Dec-RRT (``rrt``, ``rrt-offline``) and centralized RRT (``rrt-central``),
tracking the paths that :mod:`.ompl_search` plans.

Both replan every ``replan_every`` steps from the current pose (after an initial plan at reset
with a longer budget), keep the previous path when a replan finds no exact solution in time,
and track their path with a lookahead waypoint (:class:`~cocarry.planners.paths.PathTracker`)
and the controllers of :mod:`cocarry.planners.control`, with gains
:data:`~cocarry.planners.control.TRACKING_KP`. With no path at all (no plan ever found) the
waypoint is the goal centre at the current heading. After each ``act``, ``last_plan`` holds the
rest of the path as :data:`PLAN_HORIZON` future poses (what the episode runner records) and
``path`` the path itself.

- ``rrt`` (Dec-RRT): plans for the table alone and drives only its own end
  (:class:`~cocarry.planners.control.EndController`); the other end's force comes from the
  handle sensor or the motion estimate (``partner_force="sensor" | "estimate"``). ``rrt``
  searches on a thread of its own (``act`` never waits for a search), ``rrt-offline`` inside
  ``act`` (with ``max_checks`` caps, reproducible).
- ``rrt-central``: plans for the team and allocates the wrench to both ends
  (:class:`~cocarry.planners.control.TeamController`), outputting its own slot's share. When it
  holds both slots of one episode, the two instances share one planner state: the second one
  reset with the same scenario joins the first's (a process-local registry keyed by the
  scenario), and each step's team action is computed once, so the two ends apply the two
  halves of the same allocation exactly.
"""

from __future__ import annotations

import weakref
from typing import Any

import numpy as np

from cocarry.planners import paths
from cocarry.planners.background import PlanningThread, planning_summary
from cocarry.planners.control import (
    TRACKING_KP,
    EndController,
    ForceSource,
    Normalize,
    Role,
    TeamController,
)
from cocarry.planners.human_timing import Hesitation
from cocarry.planners.ompl_search import (
    DEFAULT_TEAM_SPEED,
    FRAME_BUDGET,
    RRTConfig,
    RRTPath,
    as_scenario,
    cached_planner,
    draw_seed,
)
from cocarry.sim.scenario import Scenario

DEFAULT_RRT_CONFIG = RRTConfig()  # the partners' search settings unless given
PLAN_HORIZON = 90  # steps of a recorded plan (3 s, the VRNN's prediction period)
# OMPL's search calls the Python validity checker all the time, holding the GIL: hand it over
# every 0.5 ms (Python's default: 5 ms) so that act waits at most about that long
SEARCH_SWITCH_INTERVAL_S = 0.0005


class _Tracking:
    """A planner's path-following state: the current path, when to replan, the waypoint.

    With ``realtime`` the searches run on a :class:`~cocarry.planners.background.PlanningThread`
    and :meth:`waypoint` only submits and collects them; without it :meth:`waypoint` searches
    in the caller's thread every ``replan_every`` steps."""

    def __init__(
        self,
        scenario: Scenario,
        config: RRTConfig,
        budget: float,
        max_checks: int | None,
        replan_every: int,
        lookahead: float,
        realtime: bool = False,
    ) -> None:
        self.scenario = scenario
        self.planner = cached_planner(scenario.to_json(), config)
        self.budget, self.max_checks = budget, max_checks
        self.replan_every, self.lookahead = replan_every, lookahead
        self.tracker: paths.PathTracker | None = None
        self.last_result: RRTPath | None = None
        self.worker: PlanningThread[RRTPath] | None = (
            PlanningThread(
                self._search, name="cocarry-rrt", switch_interval=SEARCH_SWITCH_INTERVAL_S
            )
            if realtime
            else None
        )
        self.path_frame = 0  # frame the tracked path was planned from
        self._requested = self._adopted = (
            0  # frames of the newest request and of the newest result taken
        )
        self.searches: list[float] = []  # seconds of each finished background search
        self.path_ages: list[int] = []  # frames since the tracked path's search, at each step

    def _search(self, request: tuple[np.ndarray, int, float]) -> RRTPath:
        pose, seed, budget = request
        return self.planner.plan(pose, seed, time_limit=budget, max_checks=self.max_checks)

    def _take(self, result: RRTPath, frame: int) -> None:
        self.last_result = result
        if result.exact:
            assert result.path is not None  # an exact search always has its path
            self.tracker = paths.PathTracker(result.path, self.planner.config.rot_weight)
            self.path_frame = frame

    def replan(
        self,
        pose: np.ndarray,
        seed: int,
        budget: float,
        max_checks: int | None = None,
        frame: int = 0,
    ) -> None:
        """Search from ``pose`` now, in this thread; an exact path replaces the tracked one."""
        checks = self.max_checks if max_checks is None else max_checks
        self._take(self.planner.plan(pose, seed, time_limit=budget, max_checks=checks), frame)

    def waypoint(self, obs: dict, rng: np.random.Generator) -> np.ndarray | None:
        """The waypoint for this step. Without a path: the goal centre at the current heading,
        or, in real time, None (the partner then complies with the other end)."""
        pose = np.asarray(obs["table_pose"], dtype=np.float64)
        step = int(obs["step"])
        if self.worker is None:
            if step > 0 and step % self.replan_every == 0:
                self.replan(pose, draw_seed(rng), self.budget, frame=step)
        else:
            finished = self.worker.latest()
            if finished is not None and finished.frame > self._adopted:
                self._adopted = finished.frame
                self.searches.append(finished.seconds)
                self._take(finished.result, finished.frame)
            if step - self._requested >= self.replan_every:
                self.worker.submit(step, (pose.copy(), draw_seed(rng), self.budget))
                self._requested = step
        if self.tracker is None:
            if self.worker is not None:
                return None
            return np.array([self.scenario.goal[0], self.scenario.goal[1], pose[2]])
        if self.worker is not None:
            self.path_ages.append(step - self.path_frame)
        return self.tracker.waypoint(pose, self.lookahead)

    @property
    def path(self) -> np.ndarray | None:
        return None if self.tracker is None else self.tracker.path

    def future(self) -> np.ndarray | None:
        """The rest of the path as a time series: :data:`PLAN_HORIZON` poses, one per step at
        :data:`~cocarry.planners.ompl_search.DEFAULT_TEAM_SPEED`, from the current progress
        (the form episodes record)."""
        if self.tracker is None:
            return None
        t = self.tracker
        step = DEFAULT_TEAM_SPEED * self.scenario.dt
        s = t.progress + step * np.arange(1, PLAN_HORIZON + 1)
        return paths.poses_at(t.path, s, t.rot_weight)


class RRTPartner:
    """Settings, start-up and read-outs shared by both RRT partners (not a partner itself).

    Args:
        role, rng: the partner protocol's; ``rng`` seeds every plan.
        config: RRT settings.
        budget: seconds per replan (one frame by default); ``initial_budget`` for the plan at reset.
        max_checks: optional validity-check cap per plan (deterministic searches);
            ``initial_max_checks`` for the plan at reset (default: ``max_checks``).
        replan_every: replan every this many steps.
        lookahead: px along the path to the waypoint.
        kp, normalize: controller gain(s) and force normalisation (:mod:`cocarry.planners.control`).
        realtime: replan on a worker thread (``act`` never waits for a search; Dec-RRT only).
    """

    def __init__(
        self,
        role: Role,
        rng: np.random.Generator,
        *,
        config: RRTConfig = DEFAULT_RRT_CONFIG,
        budget: float = FRAME_BUDGET,
        initial_budget: float = 1.0,
        max_checks: int | None = None,
        initial_max_checks: int | None = None,
        replan_every: int = 1,
        lookahead: float = 20.0,
        kp: float | tuple[float, float, float] = TRACKING_KP,
        normalize: Normalize = "unit",
        realtime: bool = False,
    ) -> None:
        if role not in ("robot", "human"):
            raise ValueError(f"role must be 'robot' or 'human', got {role!r}")
        if not (budget > 0 and initial_budget > 0):
            raise ValueError(f"planning budgets must be > 0 s, got {budget!r}, {initial_budget!r}")
        if replan_every < 1:
            raise ValueError(f"replan_every must be >= 1, got {replan_every!r}")
        if not lookahead >= 0:
            raise ValueError(f"lookahead must be >= 0 px, got {lookahead!r}")
        self.role, self.rng, self.config = role, rng, config
        self.budget, self.initial_budget, self.max_checks = budget, initial_budget, max_checks
        self.initial_max_checks = initial_max_checks
        self.replan_every, self.lookahead = replan_every, lookahead
        self.kp, self.normalize = kp, normalize
        self.realtime = bool(realtime)

    def _start_tracking(self, scenario: Scenario) -> _Tracking:
        tracking = _Tracking(
            scenario,
            self.config,
            self.budget,
            self.max_checks,
            self.replan_every,
            self.lookahead,
            self.realtime,
        )
        tracking.replan(
            scenario.table_init, draw_seed(self.rng), self.initial_budget, self.initial_max_checks
        )
        return tracking

    def _tracking_now(self) -> _Tracking | None:
        raise NotImplementedError

    @property
    def path(self) -> np.ndarray | None:
        """The path being tracked (K, 3), or None before the first solution."""
        tracking = self._tracking_now()
        return None if tracking is None else tracking.path

    @property
    def last_plan(self) -> np.ndarray | None:
        """The plan after the last ``act`` as (PLAN_HORIZON, 3) future poses (recorded by the
        episode runner), or None before the first solution."""
        tracking = self._tracking_now()
        return None if tracking is None else tracking.future()

    @property
    def last_result(self) -> RRTPath | None:
        """The outcome of the latest search (also when it failed and the path was kept)."""
        tracking = self._tracking_now()
        return None if tracking is None else tracking.last_result


class DecRRT(RRTPartner):
    """Dec-RRT: plans for the table alone and pushes only its own end (module docstring).

    Takes the arguments of :class:`RRTPartner` and ``partner_force``: where the other end's
    force comes from, ``"estimate"`` (from the table's motion) or ``"sensor"``. ``effort``
    scales every push (1, the default: full strength, the paper's baseline); ``hesitate=True``
    gives the end a person's timing, a reaction time and brief idle spells at the
    demonstrations' rates (:class:`~cocarry.planners.human_timing.Hesitation`), so the baseline
    is not told from a person by never letting go alone.
    """

    name = "rrt"

    def __init__(
        self,
        role: Role,
        rng: np.random.Generator,
        *,
        partner_force: ForceSource = "estimate",
        effort: float = 1.0,
        hesitate: bool = False,
        **settings: Any,
    ) -> None:
        super().__init__(role, rng, **settings)
        if isinstance(effort, bool) or not (isinstance(effort, (int, float)) and 0 < effort <= 1):
            raise ValueError(f"rrt option effort must be in (0, 1], got {effort!r}")
        if not isinstance(hesitate, bool):
            raise ValueError(f"rrt option hesitate must be true or false, got {hesitate!r}")
        self.controller = EndController(role, self.kp, partner_force, self.normalize)
        self.wants_partner_force = self.controller.wants_partner_force
        self.effort = float(effort)
        # its own stream, so the searches' seeds are the same with or without it
        self.hesitation = Hesitation(rng.spawn(1)[0]) if hesitate else None
        self._tracking: _Tracking | None = None
        self.fallback_frames = 0

    def reset(self, scenario: dict) -> None:
        self.close()
        self._tracking = self._start_tracking(as_scenario(scenario))
        self.controller.reset()
        self.fallback_frames = 0
        if self.hesitation is not None:
            self.hesitation.reset()

    def act(self, obs: dict) -> np.ndarray:
        if self._tracking is None:
            raise RuntimeError("DecRRT.act called before reset(scenario)")
        waypoint = self._tracking.waypoint(obs, self.rng)
        if waypoint is None:  # real time, no path yet: follow the partner, never push against it
            self.fallback_frames += 1
            action = self.controller.comply(obs)
        else:
            action = self.effort * self.controller.act(obs, waypoint)
        if self.hesitation is not None and self.hesitation.idle():
            return np.zeros(2)
        return action

    def close(self) -> None:
        """Stop the search thread of the episode under way (real time)."""
        if self._tracking is not None and self._tracking.worker is not None:
            self._tracking.worker.close()

    def planning_stats(self) -> dict[str, Any]:
        """This episode's searches (:func:`~cocarry.planners.background.planning_summary`)."""
        t = self._tracking
        if t is None:
            return {}
        return planning_summary(
            "realtime" if self.realtime else "offline",
            t.searches,
            t.path_ages,
            len(t.path_ages) + self.fallback_frames,
            t.scenario.dt,
            self.fallback_frames,
        )

    def _tracking_now(self) -> _Tracking | None:
        return self._tracking


class _TeamState:
    """Planning state shared by the rrt-central instances of one episode."""

    def __init__(self, tracking: _Tracking, controller: TeamController) -> None:
        self.tracking = tracking
        self.controller = controller
        self.members: set[str] = set()
        self.last_step: int | None = None
        self.last_pose: np.ndarray | None = None
        self.action = np.zeros(4)

    def team_action(self, obs: dict, rng: np.random.Generator) -> np.ndarray:
        step, pose = int(obs["step"]), np.asarray(obs["table_pose"], dtype=np.float64)
        if (
            step != self.last_step
            or self.last_pose is None
            or not np.array_equal(pose, self.last_pose)
        ):
            waypoint = self.tracking.waypoint(obs, rng)
            # None only in real time, and rrt-central never plans in real time
            assert waypoint is not None
            self.action = self.controller.act(obs, waypoint)
            self.last_step, self.last_pose = step, pose.copy()
        return self.action


_TEAM_STATES: weakref.WeakValueDictionary[str, _TeamState] = weakref.WeakValueDictionary()


class CentralRRT(RRTPartner):
    """Centralized RRT: plans for the team and drives both ends; acts for its own slot.

    Takes the arguments of :class:`RRTPartner`. It never needs the other end's force: it
    assumes the other end applies the other half of its allocation.
    """

    name = "rrt-central"
    wants_partner_force = False

    def __init__(self, role: Role, rng: np.random.Generator, **settings: Any) -> None:
        if settings.get("realtime"):
            raise ValueError("rrt-central plans in act (realtime is for Dec-RRT)")
        super().__init__(role, rng, **settings)
        self._state: _TeamState | None = None

    def reset(self, scenario: dict) -> None:
        sc = as_scenario(scenario)
        key = sc.to_json()
        state = _TEAM_STATES.get(key)
        # join the other slot's fresh state, else (a new episode) start one
        if state is None or self.role in state.members or state.last_step is not None:
            state = _TeamState(self._start_tracking(sc), TeamController(self.kp, self.normalize))
            _TEAM_STATES[key] = state
        state.members.add(self.role)
        self._state = state

    def act(self, obs: dict) -> np.ndarray:
        if self._state is None:
            raise RuntimeError("CentralRRT.act called before reset(scenario)")
        a = self._state.team_action(obs, self.rng)
        return (a[0:2] if self.role == "robot" else a[2:4]).copy()

    def _tracking_now(self) -> _Tracking | None:
        return None if self._state is None else self._state.tracking


def rrt(role: Role, rng: np.random.Generator, **settings: Any) -> DecRRT:
    """Factory for the built-in partner ``rrt`` (Dec-RRT searching on a worker thread;
    ``settings`` as :class:`DecRRT`)."""
    return DecRRT(role, rng, **{"realtime": True, **settings})


def rrt_offline(role: Role, rng: np.random.Generator, **settings: Any) -> DecRRT:
    """Factory for ``rrt-offline``: Dec-RRT searching inside ``act`` (with ``max_checks`` caps,
    reproducible)."""
    return DecRRT(role, rng, **{"realtime": False, **settings})


def rrt_central(role: Role, rng: np.random.Generator, **settings: Any) -> CentralRRT:
    """Factory for the built-in partner ``rrt-central`` (centralized RRT; ``settings`` as
    :class:`CentralRRT`)."""
    return CentralRRT(role, rng, **settings)
