"""The episode loop: two partners carry the table through one scenario, one step at a time.

Every front end drives this one loop: :func:`run_episode` (dataset building, evaluation
sweeps) steps it to the end at once, ``cocarry play`` and the study window step it once per
window frame, and a server or a robot bridge steps it once per tick of its own. A person's end
is a partner like any other (``cocarry play`` wraps the keys and joysticks in one), so every
front end records the same :class:`~cocarry.data.episode.Episode` for the same partners.

Per frame (:meth:`EpisodeLoop.step`)::

    loop = EpisodeLoop(robot, human, clock="external")
    loop.reset(scenario)                 # partners' reset(scenario dict); the clock starts
    while loop.outcome is None:
        frame = loop.step()              # both partners act once, the table moves one dt
    episode = loop.finish(meta)          # what happened, as an Episode (not yet written)

The loop steps the same :class:`~cocarry.sim.batch.BatchSim` kernel the Gymnasium env uses
(N = 1, same reset and update), so an episode is exactly what
:class:`~cocarry.sim.table_carry.TableCarryEnv` gives for the same actions; it skips the env's
per-step info dicts, which would cost more than the physics.

Step ``t`` (time ``t * dt`` s at its start, ``dt`` the scenario's, 1/30 s): each partner gets
:func:`cocarry.partners.protocol.observation` of the state at the start of the step (its own
last applied action; ``partner_force``, the other's last applied action, only for partners
that set ``wants_partner_force = True``); its output goes through
:func:`~cocarry.partners.protocol.checked_action` (robot first, then human). The episode ends
when the table touches the goal ("success"), an obstacle or the wall ("obstacle", "wall"), or
after ``max_steps`` steps ("timeout").

Recorded per step: the state at its start, the applied joint action [robot fx, fy, human fx,
fy], the reward and the interaction force the step returned, and the plan of the partner
exposing ``last_plan`` ((H, 3) poses or None after ``act``; the robot's, else the human's).
:meth:`EpisodeLoop.finish` adds, on the realtime clock, the timing (``extra["timing"]``,
:meth:`~cocarry.data.pacing.RealtimeClock.stats`) and, on the realtime or external clock, a
robot's ``planning_stats()`` (``extra["planner"]``): plan rates and ages mean something only
when the world ran in wall-clock time.

Who owns the clock (:mod:`cocarry.data.pacing`): ``"offline"``, nobody (each step as soon as
both partners answered; reproducible); ``"realtime"``, the loop (``step`` sleeps until its frame
is due, 30 Hz of wall time, and applies the robot's actions as late as its compute time makes
them); ``"external"``, the caller (one ``step`` per frame of its own; the loop never sleeps and
waits for every ``act``); ``"auto"`` (default), realtime for partners that plan in real time
(``vrnn``, ``rrt``) and offline for all others.

Many loops at once (:func:`step_together`): a server holding many rooms steps every live loop
in one call per frame. Each loop's partners act exactly as in its own
:meth:`~EpisodeLoop.step` (loop by loop, robot first), all the tables then move in one
:meth:`~cocarry.sim.batch.BatchSim.advance` over the loops' scenes (one call per distinct
window, parameters and interaction penalty; one call in practice), and each loop records its
step as its own ``step`` would: the same frames, episodes and partner calls, bit for bit.
"""

from __future__ import annotations

import threading
from collections.abc import Mapping, Sequence
from typing import Any, NamedTuple

import numpy as np

from cocarry.data.episode import Episode
from cocarry.data.pacing import EXTERNAL, RealtimeClock, clock_kind, make_clock
from cocarry.data.recorder import checked_meta, common_plans
from cocarry.partners.protocol import Partner, checked_action, observation
from cocarry.sim import geometry
from cocarry.sim.angles import TWO_PI
from cocarry.sim.batch import BatchSim, StepResult
from cocarry.sim.maps import validate_scenario
from cocarry.sim.params import DEFAULT_PARAMS, TableParams
from cocarry.sim.scenario import Scenario
from cocarry.sim.table_carry import MAX_STEPS, coerce_scenario

_OUTCOME = {geometry.SUCCESS: "success", geometry.OBSTACLE: "obstacle", geometry.WALL: "wall"}
_ONE_SCENE = np.zeros(1, dtype=np.int64)
# Frame(...) runs NamedTuple's Python-level __new__; tuple.__new__ builds the same tuple in C,
# which the per-step cost notices
_new_frame = tuple.__new__


class Frame(NamedTuple):
    """What one :meth:`EpisodeLoop.step` did. The arrays belong to the loop (``state`` is a
    view of its buffer, valid until the next :meth:`~EpisodeLoop.reset`): read them, copy
    what you keep."""

    step: int  # index of the step taken; it started at time step * dt (s)
    state: np.ndarray  # (6,) state after the step: x, y (px), theta (rad), vx, vy, omega
    robot_action: np.ndarray  # (2,) force applied at the robot's end (fx, fy), in [-1, 1]
    human_action: np.ndarray  # (2,) force applied at the human's end (fx, fy), in [-1, 1]
    reward: float  # the step's reward (shaped, at the new pose)
    interaction_force: float  # (F1 - F2).(p1 - p2) at the state the step started from
    outcome: str | None  # None while the episode goes on, else how it ended


class EpisodeLoop:
    """One episode at a time of ``robot`` (player 1) and ``human`` (player 2); see the module
    docstring for the per-frame contract, what is recorded and who owns the clock.

    ``reset(scenario)`` starts an episode (and drops one under way), ``step()`` takes one step
    and returns its :class:`Frame`, ``finish(meta)`` returns the ended episode as an
    :class:`~cocarry.data.episode.Episode`. The partners stay the loop's for all its episodes;
    whoever made them closes them. ``clock``: ``"auto"``, ``"offline"``, ``"realtime"``,
    ``"external"`` or a :class:`~cocarry.data.pacing.RealtimeClock`; it is checked against the
    partners here (a real-time planner on the offline clock is a ``ValueError``). One caller
    drives a loop: it holds no lock, so a server steps it from one thread.
    """

    def __init__(
        self,
        robot: Partner,
        human: Partner,
        *,
        params: TableParams = DEFAULT_PARAMS,
        max_steps: int = MAX_STEPS,
        interaction_penalty: float = 0.0,
        clock: str | RealtimeClock = "auto",
    ) -> None:
        if max_steps < 1:
            raise ValueError(f"max_steps must be >= 1, got {max_steps}")
        self.robot, self.human = robot, human
        self.params = params
        self.max_steps = int(max_steps)
        self.interaction_penalty = float(interaction_penalty)
        self.clock = clock_kind(clock, robot, human)  # "offline", "realtime" or "external"
        self._pacer = make_clock(clock, robot, human)
        self.scenario: Scenario | None = None
        self.steps = 0  # steps taken in this episode
        self.outcome: str | None = None  # None while the episode goes on (or before reset)
        self._sim: BatchSim | None = None

    # -- the episode's state --------------------------------------------------------------

    @property
    def state(self) -> np.ndarray:
        """The current state (6,): x, y (px), theta (rad, [0, 2 pi)), vx, vy (px/s), omega
        (rad/s); a view, valid until the next reset."""
        return self._states[self.steps]

    @property
    def trajectory(self) -> np.ndarray:
        """The states so far, (steps + 1, 6): the initial one, then one after each step."""
        return self._states[: self.steps + 1]

    @property
    def last_action(self) -> np.ndarray:
        """The joint action (4,) of the last step; zeros before the first."""
        return self._actions[self.steps - 1] if self.steps else np.zeros(4)

    # -- one episode ----------------------------------------------------------------------

    def reset(self, scenario: Scenario | dict) -> None:
        """Start an episode on ``scenario`` (a Scenario or its dict): validate it, reset both
        partners (``reset(scenario.to_dict())``, robot first) and start the clock; frame 0 is
        due now. An episode under way is dropped."""
        sc = coerce_scenario(scenario)
        if self._sim is None or sc is not self.scenario:
            validate_scenario(sc)
            self._sim = BatchSim(geometry.as_packed(sc), 1, self.params, self.interaction_penalty)
        self.scenario = sc
        self.steps = 0
        self.outcome = None
        # _states[t] is the state at the start of step t; step t reads row t and writes t + 1.
        # Fresh buffers per episode: a finished Episode keeps views of the old ones.
        self._states = np.empty((self.max_steps + 1, 6))
        self._states[0] = 0.0
        self._states[0, :3] = sc.table_init
        self._states[0, 2] %= TWO_PI
        self._actions = np.empty((self.max_steps, 4))
        self._rewards: list[float] = []
        self._f_int: list[float] = []
        self._plans: list[np.ndarray | None] = []
        robot, human = self.robot, self.human
        robot.reset(sc.to_dict())
        human.reset(sc.to_dict())
        self._robot_pf = bool(getattr(robot, "wants_partner_force", False))
        self._human_pf = bool(getattr(human, "wants_partner_force", False))
        self._plan_source = (
            robot if hasattr(robot, "last_plan") else human if hasattr(human, "last_plan") else None
        )
        self._last_r = self._last_h = np.zeros(2)
        self._dt = sc.dt
        self._pending: tuple[int, np.ndarray] | None = None  # realtime: (step it applies, action)
        self._robot_free = 0  # realtime: the first step at which the robot is asked again
        if self._pacer is not None:
            self._pacer.start(sc.dt)

    def step(self) -> Frame:
        """Take one step: both partners act on the state at its start, the table moves one
        ``dt``. On the realtime clock this first sleeps until the step is due. Raises
        ``RuntimeError`` before :meth:`reset` or once the episode has ended, and
        :class:`~cocarry.partners.protocol.PartnerError` for a partner's bad action."""
        if self.outcome is not None or self._sim is None:
            raise RuntimeError("step(): no episode under way; reset() starts one")
        t = self.steps
        robot, human = self.robot, self.human
        row = self._states[t]
        now = t * self._dt
        last_r, last_h = self._last_r, self._last_h
        pacer = self._pacer
        if pacer is None:
            a_r = self._ask(robot, "robot", t, last_r, last_h, self._robot_pf)
        else:
            pacer.wait_for(t)
            a_r = last_r
            pending = self._pending
            if pending is not None and pending[0] == t:
                a_r, pending = pending[1], None
            elif t >= self._robot_free:
                obs = observation(now, t, row, last_r, last_h if self._robot_pf else None)
                new, lag = pacer.timed(lambda: robot.act(obs))
                new = checked_action(robot, new, "robot")
                self._robot_free = t + lag + 1
                if lag == 0:
                    a_r = new
                else:
                    pending = (t + lag, new)
            if pending is not None:  # the robot is still computing: its previous action holds
                pacer.held_frames += 1
            self._pending = pending
        a_h = self._ask(human, "human", t, last_h, last_r, self._human_pf)
        plan = self._take_plan()
        joint = self._actions[t : t + 1]
        joint[0, :2] = a_r
        joint[0, 2:] = a_h
        result = self._sim.advance(self._states[t : t + 1], joint, _ONE_SCENE)
        return _record(self, a_r, a_h, plan, joint[0], result, 0)

    def _ask(
        self,
        partner: Partner,
        role: str,
        t: int,
        own: np.ndarray,
        other: np.ndarray,
        wants_partner_force: bool,
    ) -> np.ndarray:
        """``partner``'s checked action on the state at the start of step ``t``."""
        obs = observation(
            t * self._dt, t, self._states[t], own, other if wants_partner_force else None
        )
        return checked_action(partner, partner.act(obs), role)

    def _take_plan(self) -> np.ndarray | None:
        """A copy of the plan partner's ``last_plan`` after this step's ``act`` (None when it
        has none)."""
        if self._plan_source is None:
            return None
        plan = self._plan_source.last_plan
        return None if plan is None else np.array(plan, dtype=np.float64)

    def finish(self, meta: Mapping[str, Any] | None = None) -> Episode:
        """The ended episode as an :class:`~cocarry.data.episode.Episode` (validated, not
        written). ``meta`` may hold ``source`` (default "synthetic"), ``participants``
        (default: each partner's ``name`` attribute or class name), ``seed`` and ``extra``;
        the clock's records are added to ``extra`` (module docstring). Plans are stored as
        :func:`~cocarry.data.recorder.common_plans` leaves them (cut to the shortest horizon).
        ``RuntimeError`` while the episode goes on."""
        meta = checked_meta(meta)
        sc = self.scenario
        if self.outcome is None or sc is None:
            raise RuntimeError("finish(): the episode has not ended; step() until it does")
        records: dict[str, Any] = {}
        if self._pacer is not None:
            records["timing"] = self._pacer.stats()
        stats = getattr(self.robot, "planning_stats", None)
        if callable(stats) and self.clock != "offline":
            records["planner"] = stats()
        if records:
            meta["extra"] = {**dict(meta.get("extra") or {}), **records}
        meta.setdefault("source", "synthetic")
        meta.setdefault("participants", (_name(self.robot), _name(self.human)))
        n = self.steps
        return Episode.from_rollout(
            sc,
            self._states[:n],
            self._actions[:n],
            np.array(self._rewards),
            outcome=self.outcome,
            final_state=self._states[n],
            interaction_force=np.array(self._f_int),
            plans=common_plans(self._plans),
            params=self.params,
            **meta,
        )


def run_episode(
    scenario: Scenario | dict,
    robot: Partner,
    human: Partner,
    *,
    params: TableParams = DEFAULT_PARAMS,
    max_steps: int = MAX_STEPS,
    interaction_penalty: float = 0.0,
    meta: Mapping[str, Any] | None = None,
    clock: str | RealtimeClock = "auto",
) -> Episode:
    """Play ``scenario`` with ``robot`` (player 1) and ``human`` (player 2) until the goal is
    touched, the table collides, or ``max_steps`` pass (outcome "timeout"): an
    :class:`EpisodeLoop` stepped to the end.

    ``meta``: as :meth:`EpisodeLoop.finish`. ``clock``: ``"auto"``, ``"offline"``,
    ``"realtime"`` or a :class:`~cocarry.data.pacing.RealtimeClock` (``"external"`` is for
    front ends that step the loop in time of their own).
    """
    meta = checked_meta(meta)
    if clock == EXTERNAL:
        raise ValueError(
            "run_episode paces its own steps: use clock 'auto', 'offline' or 'realtime' "
            "(an EpisodeLoop stepped by its caller takes 'external')"
        )
    loop = EpisodeLoop(
        robot,
        human,
        params=params,
        max_steps=max_steps,
        interaction_penalty=interaction_penalty,
        clock=clock,
    )
    loop.reset(scenario)
    step = loop.step
    while step().outcome is None:
        pass
    return loop.finish(meta)


class _Batch:
    """One simulator over a group's scenes, one scene per table in the group's order; reused
    while the group's loops keep the same scenario objects."""

    def __init__(self, scenes: tuple[Scenario, ...], params: TableParams, penalty: float) -> None:
        self.scenes = scenes
        self.sim = BatchSim(
            geometry.PackedScenes.from_scenarios(scenes), len(scenes), params, penalty
        )


# each thread's groups of its last call (window, params, penalty -> _Batch): a server's tick
# repacks the scenes only when a room starts or ends an episode
_batches = threading.local()


def step_together(
    loops: Sequence[EpisodeLoop],
    *,
    failed: list[tuple[int, Exception]] | None = None,
) -> list[Frame | None]:
    """One step of every loop in ``loops`` (each under way, on the offline or external clock,
    each given once), with the tables advanced together; returns each loop's :class:`Frame`
    in order. The result is what ``[loop.step() for loop in loops]`` gives, bit for bit, and
    so is every recorded episode (module docstring).

    A partner that raises (its own error, or a :class:`~cocarry.partners.protocol.PartnerError`
    for a bad action) stops the call before any table moves, unless ``failed`` is a list: then
    that loop takes no step (its entry is None, its partners may have acted once), the pair
    ``(index, exception)`` is appended to ``failed``, and the other loops step as usual. A loop
    not under way, on the realtime clock (which sleeps per loop) or given twice is a
    ``RuntimeError`` / ``ValueError`` before any partner acts."""
    if len({id(loop) for loop in loops}) != len(loops):
        raise ValueError("step_together(): a loop is given twice")
    for loop in loops:
        if loop.outcome is not None or loop._sim is None:
            raise RuntimeError("step_together(): a loop has no episode under way")
        if loop._pacer is not None:
            raise ValueError(
                "step_together(): a loop paces itself on the realtime clock; loops stepped "
                "together take the 'external' (or 'offline') clock"
            )
    frames: list[Frame | None] = [None] * len(loops)
    acted: list[tuple[int, np.ndarray, np.ndarray, np.ndarray | None]] = []
    for i, loop in enumerate(loops):
        t = loop.steps
        last_r, last_h = loop._last_r, loop._last_h
        try:
            a_r = loop._ask(loop.robot, "robot", t, last_r, last_h, loop._robot_pf)
            a_h = loop._ask(loop.human, "human", t, last_h, last_r, loop._human_pf)
        except Exception as exc:
            if failed is None:
                raise
            failed.append((i, exc))
            continue
        acted.append((i, a_r, a_h, loop._take_plan()))
    # tables that share a window, parameters and penalty move in one advance (one group)
    groups: dict[tuple[Any, ...], list[tuple[int, np.ndarray, np.ndarray, np.ndarray | None]]] = {}
    group_scenes: dict[tuple[Any, ...], list[Scenario]] = {}
    for item in acted:
        loop = loops[item[0]]
        sc = loop.scenario
        assert sc is not None  # under way
        key = (tuple(sc.window.tolist()), loop.params, loop.interaction_penalty)
        groups.setdefault(key, []).append(item)
        group_scenes.setdefault(key, []).append(sc)
    cache: dict[tuple[Any, ...], _Batch] = getattr(_batches, "groups", {})
    kept: dict[tuple[Any, ...], _Batch] = {}
    for key, items in groups.items():
        scenes = tuple(group_scenes[key])
        batch = cache.get(key)
        if (
            batch is None
            or len(batch.scenes) != len(scenes)
            or any(a is not b for a, b in zip(batch.scenes, scenes, strict=True))
        ):
            batch = _Batch(scenes, key[1], key[2])
        kept[key] = batch
        n = len(items)
        states = np.empty((n, 6))
        joint = np.empty((n, 4))
        for j, (i, a_r, a_h, _) in enumerate(items):
            loop = loops[i]
            states[j] = loop._states[loop.steps]
            joint[j, :2] = a_r
            joint[j, 2:] = a_h
        result = batch.sim.advance(states, joint, np.arange(n, dtype=np.int64))
        for j, (i, a_r, a_h, plan) in enumerate(items):
            frames[i] = _record(loops[i], a_r, a_h, plan, joint[j], result, j)
    _batches.groups = kept
    return frames


def _record(
    loop: EpisodeLoop,
    a_r: np.ndarray,
    a_h: np.ndarray,
    plan: np.ndarray | None,
    joint: np.ndarray,
    result: StepResult,
    j: int,
) -> Frame:
    """Record row ``j`` of a batched ``result`` as ``loop``'s step: what
    :meth:`EpisodeLoop.step` records after its own ``advance``."""
    t = loop.steps
    if loop._plan_source is not None:
        loop._plans.append(plan)
    loop._actions[t] = joint
    after = loop._states[t + 1]
    after[:] = result.state[j]
    reward = result.reward.item(j)
    f_int = result.interaction_force.item(j)
    loop._rewards.append(reward)
    loop._f_int.append(f_int)
    loop._last_r, loop._last_h = a_r, a_h
    loop.steps = t + 1
    code = result.outcome.item(j)
    if code != geometry.NONE:
        loop.outcome = _OUTCOME[code]
    elif t + 1 == loop.max_steps:
        loop.outcome = "timeout"
    return _new_frame(Frame, (t, after, a_r, a_h, reward, f_int, loop.outcome))


def _name(partner: Any) -> str:
    return str(getattr(partner, "name", "") or type(partner).__name__)
