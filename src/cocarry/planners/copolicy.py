"""The learned joint co-policies (``diffusion``, ``diffusion-h``, ``bc``) as a partner.

A co-policy (:mod:`cocarry.models.copolicy`) predicts the *joint* action [robot fx, fy, human
fx, fy] of the whole team for :data:`~cocarry.models.copolicy.HORIZON` policy steps of
:data:`~cocarry.models.copolicy.FRAME_STEP` frames each (10 Hz at the simulator's 30 Hz). This
partner holds one end and applies its own part of that prediction (the robot's first two
components in the robot slot, the human's last two in the human slot), in a receding horizon:
every ``FRAME_STEP`` frames it plans from the newest history, and until the next plan it
executes the current one.

Alignment. A plan made from the history at frame ``f`` starts at the first observation step
(frame ``f - (OBS_STEPS - 1) FRAME_STEP``), so its action for frame ``f`` is row
:data:`~cocarry.models.copolicy.EXECUTED`; at a frame ``g >= f`` the partner applies row
``EXECUTED + (g - f) // FRAME_STEP``, each row held for ``FRAME_STEP`` frames. A plan whose
rows are used up, or (real time) that is older than ``max_plan_age_s``, is not used.

Inputs. The history is :func:`~cocarry.models.copolicy.recent_inputs` of the states seen so
far and the human's per-frame forces. For ``diffusion-h`` (and only there) the human's forces
are an input: in the robot slot they are the partner's force, read from the handle's sensor
(``partner_force="sensor"``: ``obs["partner_force"]``, which the episode runner gives to
partners with ``wants_partner_force``) or by default estimated from the table's motion as
:func:`cocarry.sim.dynamics.partner_force` does (:class:`~cocarry.planners.control.
PartnerForceEstimator`, exact in the simulator); in the human slot they are its own applied
forces.

Warm start (``warm_start``, on by default; diffusion only). Each denoising starts from the
previous plan shifted by the policy steps elapsed since it was made, its last action
repeated at the end (:func:`shifted_plan`), as :meth:`~cocarry.models.copolicy.JointPolicy.
sample` describes; a previous plan with no row left is not used.

Real time (``realtime=True``: ``diffusion``, ``diffusion-h``, ``bc``). Planning runs on a
:class:`~cocarry.planners.background.PlanningThread`: ``act`` records the state, submits the
newest inputs every ``FRAME_STEP`` frames and takes the newest finished plan, aligned by its
age, so ``act`` never waits for the policy. Until a usable plan exists (start-up, a stall, a
plan too old) the partner complies with its partner, pushing the way and as hard as the
partner does, as :class:`~cocarry.planners.vrnn_planner.VRNNPlanner` does
(:meth:`~cocarry.planners.control.EndController.comply`). The first calls' costs (torch's
kernels and allocations) are paid when the partner is made (in either mode), by plans on a
scene of its own, once per policy and process (``warmup_ms`` in
:meth:`CoPolicyPlanner.planning_stats`). With ``realtime=False`` (the ``-offline`` names)
``act`` plans itself and waits for each cycle, so the episode depends only on the seed: the
mode for reproducible sweeps.

Options (partner spec ``diffusion?steps=8&warm_start=false&model=PATH``; defaults and why):

- ``model``: a checkpoint file or run directory (:func:`~cocarry.models.copolicy.load_policy`);
  default the checkpoint shipped for the partner's kind. Its kind must be the partner's.
- ``steps``: denoising steps per plan; default the checkpoint's own (what it was tuned and
  timed with). Not an option of ``bc``, which has none.
- ``warm_start``: true (default) starts each denoising from the shifted previous plan
  (consecutive plans agree and fewer steps are needed); false starts from pure noise.
- ``max_plan_age_s``: 0.5 s (default; real time only): half the plan's reach of 1 s. The plan
  is open-loop forces; one made half a second ago no longer answers what the partner did since.
- ``partner_force``: ``"estimate"`` (default: needs nothing but the table's motion, and is exact
  in the simulator) or ``"sensor"``.

Making the partner sets torch to one intra-op thread for the process: one plan at a time
samples fastest that way, and a second thread would compete with the one that calls ``act``
(``benchmarks/bench_planner.py`` measures both).
"""

from __future__ import annotations

import math
import time
import weakref
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
import torch

from cocarry.models.copolicy import (
    ACTION_DIM,
    EXECUTED,
    FRAME_STEP,
    HORIZON,
    KINDS,
    OBS_STEPS,
    JointPolicy,
    load_policy,
    recent_inputs,
)
from cocarry.partners.protocol import PartnerError, observation
from cocarry.planners.background import CycleLog, PlanningThread
from cocarry.planners.control import FORCE_SOURCES, PartnerForceEstimator, Role
from cocarry.sim import dynamics
from cocarry.sim.params import DEFAULT_PARAMS
from cocarry.sim.scenario import Scenario

FRAME = 1.0 / 30.0
WINDOW = OBS_STEPS * FRAME_STEP  # frames of the past a policy's inputs reach back
_WARM: weakref.WeakSet[Any] = weakref.WeakSet()  # policies warmed up in this process


@dataclass(frozen=True)
class CoPolicyConfig:
    """Settings of :class:`CoPolicyPlanner` (each option, default and why: module docstring).
    Values arrive as text from partner specs, so a wrong one is a
    :class:`~cocarry.partners.protocol.PartnerError` naming the option."""

    kind: str = "diffusion"  # which co-policy: "diffusion", "diffusion-h" or "bc"
    model: str | None = None  # checkpoint file or run directory; None: the shipped one
    steps: int | None = None  # denoising steps; None: the checkpoint's own
    warm_start: bool = True  # start each denoising from the shifted previous plan
    realtime: bool = True  # plan on a worker thread; False: act waits for each cycle
    max_plan_age_s: float = 0.5  # real time: an older plan is not used (the partner complies)
    partner_force: str = "estimate"  # "estimate" (from the motion) or "sensor"

    def __post_init__(self) -> None:
        where = f"{self.kind} option"
        if self.kind not in KINDS:
            raise PartnerError(f"co-policy kind must be one of {KINDS}, got {self.kind!r}")
        if self.model is not None and not isinstance(self.model, str):
            raise PartnerError(f"{where} model must be a path, got {self.model!r}")
        if self.steps is not None:
            if self.kind == "bc":
                raise PartnerError(f"{where} steps: a BC policy has no denoising steps")
            if not isinstance(self.steps, int) or isinstance(self.steps, bool) or self.steps < 1:
                raise PartnerError(f"{where} steps must be an integer >= 1, got {self.steps!r}")
        for name in ("warm_start", "realtime"):
            value = getattr(self, name)
            if value not in (True, False) or not isinstance(value, (bool, int)):
                raise PartnerError(f"{where} {name} must be true or false (or 1, 0), got {value!r}")
            object.__setattr__(self, name, bool(value))
        age = self.max_plan_age_s
        if (
            not isinstance(age, (int, float))
            or isinstance(age, bool)
            or not (math.isfinite(age) and age > 0)
        ):
            raise PartnerError(f"{where} max_plan_age_s must be a number > 0, got {age!r}")
        if self.partner_force not in FORCE_SOURCES:
            raise PartnerError(
                f"{where} partner_force must be one of {FORCE_SOURCES}, got {self.partner_force!r}"
            )


def shifted_plan(plan: np.ndarray, steps: int) -> np.ndarray | None:
    """``plan`` (H, 4) advanced by ``steps`` >= 0 policy steps: its rows from ``steps`` on, the
    last row repeated to length H (the warm start of the plan made ``steps`` steps later);
    None when no row is left (``steps >= H``)."""
    h = len(plan)
    if steps >= h:
        return None
    return np.concatenate([plan[steps:], np.repeat(plan[-1:], steps, axis=0)])


def policy_inputs(
    states: list[np.ndarray], human: list[np.ndarray], scenario: Scenario
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`~cocarry.models.copolicy.recent_inputs` of an episode's per-frame ``states``
    (t + 1 rows of 6) and the human's forces of its finished frames (t rows of 2), reading only
    the last :data:`WINDOW` frames they reach back to (a cost that does not grow with the
    episode); the same ValueError as ``recent_inputs`` for histories of unequal lengths."""
    if len(human) == len(states) - 1 > WINDOW:
        states, human = states[-WINDOW - 1 :], human[-WINDOW:]
    return recent_inputs(np.asarray(states), np.asarray(human).reshape(-1, 2), scenario)


def roll_plan(
    state: np.ndarray, actions: np.ndarray, frame_step: int = FRAME_STEP, params=DEFAULT_PARAMS
) -> np.ndarray:
    """Table poses (m, 3) after each of the ``m`` joint ``actions`` (m, 4), each held for
    ``frame_step`` frames, from ``state`` [x, y, theta, vx, vy, omega]: the simulator's own
    dynamics (:func:`cocarry.sim.dynamics.step`), obstacles ignored."""
    a = np.asarray(actions, dtype=np.float64).reshape(-1, ACTION_DIM)
    s = np.array(state, dtype=np.float64).reshape(1, 6)
    nxt, accel = np.empty_like(s), np.empty((1, 3))
    p = params.as_array()
    poses = np.empty((len(a), 3))
    for i, row in enumerate(a):
        joint = row.reshape(1, ACTION_DIM)
        for _ in range(frame_step):
            dynamics.step(s, joint, p, out=nxt, accel_out=accel)
            s, nxt = nxt, s
        poses[i] = s[0, :3]
    return poses


@dataclass(frozen=True)
class _Request:
    """One cycle's inputs, as a snapshot: the frame they describe, the policy's inputs and the
    warm start (the tracked plan shifted to this cycle's start), if any."""

    frame: int
    obs: np.ndarray
    human: np.ndarray | None
    warm: np.ndarray | None


@dataclass(frozen=True)
class _Cycle:
    """One cycle's outcome: the plan (HORIZON, 4) in [-1, 1] and whether it was warm-started."""

    plan: np.ndarray
    warm: bool


@dataclass
class Diagnostics(CycleLog):
    """This episode's planning (:class:`~cocarry.planners.background.CycleLog`; a cycle is
    late when longer than ``FRAME_STEP`` frames)."""

    warm_started: int = 0  # cycles that started from the previous plan


class CoPolicyPlanner:
    """A co-policy holding one end of the table (module docstring). ``policy`` overrides the
    checkpoint (tests, benchmarks); otherwise ``config.model`` or the shipped one is loaded."""

    def __init__(
        self,
        role: str,
        rng: np.random.Generator,
        config: CoPolicyConfig | None = None,
        policy: JointPolicy | None = None,
    ) -> None:
        if role not in ("robot", "human"):
            raise ValueError(f"role must be 'robot' or 'human', got {role!r}")
        self.role: Role = "robot" if role == "robot" else "human"
        self.rng = rng
        self.config = c = config or CoPolicyConfig()
        self.name = c.kind
        self.policy = policy if policy is not None else _load(c)
        # one plan at a time samples fastest on one torch thread, and a second would compete
        # with the thread that calls act (cocarry.models.copolicy); a process-wide setting
        torch.set_num_threads(1)
        self.diffusion = c.kind != "bc"
        self.estimator = PartnerForceEstimator(
            "sensor" if c.partner_force == "sensor" else "estimate"
        )
        self.wants_partner_force = self.estimator.wants_partner_force
        self.max_age_frames = max(1, round(c.max_plan_age_s / FRAME))
        self._own = slice(0, 2) if self.role == "robot" else slice(2, 4)
        self.diagnostics = Diagnostics()
        self._scenario: Scenario | None = None
        self._plan: np.ndarray | None = None
        self._poses: np.ndarray | None = None
        self._worker: PlanningThread[_Cycle] | None = None
        self.warmup_ms = 1e3 * _warm_up(self)
        if c.realtime:
            self._worker = PlanningThread(self._run_cycle, name=f"cocarry-{c.kind}-{role}")

    # -- protocol -----------------------------------------------------------------------

    def reset(self, scenario: dict) -> None:
        self._scenario = (
            scenario if isinstance(scenario, Scenario) else Scenario.from_dict(scenario)
        )
        self._states: list[np.ndarray] = []  # every state seen this episode, in act order
        self._human: list[np.ndarray] = []  # the human's applied force of each finished frame
        self._plan = self._poses = None
        self._plan_frame = 0
        self._requested = -FRAME_STEP  # frame of the last request to the worker
        self._adopted = -1  # request frame of the plan in use
        self.diagnostics = Diagnostics()
        self.estimator.reset()
        if self._worker is not None:
            self._worker.reset()

    def act(self, obs: dict) -> np.ndarray:
        if self._scenario is None:
            raise RuntimeError("CoPolicyPlanner.act called before reset(scenario)")
        if self.config.realtime and self._worker is None:
            raise RuntimeError("CoPolicyPlanner.act called after close()")
        frame = int(obs["step"])
        state = np.concatenate([obs["table_pose"], obs["table_velocity"]]).astype(np.float64)
        if state.shape != (6,) or not np.isfinite(state).all():
            raise ValueError(
                f"CoPolicyPlanner: the table state must be 6 finite numbers, got {state!r}"
            )
        partner = self.estimator.update(obs)  # every frame: the estimate needs each velocity
        if self._states:  # the frame before this one is finished: record the human's force
            own = np.clip(np.asarray(obs["own_last_action"], dtype=np.float64), -1.0, 1.0)
            self._human.append(partner if self.role == "robot" else own)
        self._states.append(state)
        if not self.config.realtime:
            if self._plan is None or frame - self._plan_frame >= FRAME_STEP:
                start = time.perf_counter()
                cycle = self._run_cycle(self._request(frame))
                self._adopt(frame, cycle, time.perf_counter() - start, frame, state)
        elif self._worker is not None:
            finished = self._worker.latest()
            if finished is not None and finished.frame > self._adopted:
                self._adopt(finished.frame, finished.result, finished.seconds, frame, state)
        row = self._row(frame)
        if row is None:
            self.diagnostics.fallback_frames += 1
            action = partner.copy()  # comply: push the way and as hard as the partner does
        else:
            action = np.clip(row[self._own], -1.0, 1.0)
        # the request goes out last: the woken worker then takes the GIL after the action is made
        if self._worker is not None and frame - self._requested >= FRAME_STEP:
            self._worker.submit(frame, self._request(frame))
            self._requested = frame
        return action

    @property
    def realtime(self) -> bool:
        """Whether it plans on its own thread (episodes then run on the real-time clock)."""
        return self.config.realtime

    def close(self) -> None:
        """Stop the planning thread (real time); the partner cannot act afterwards."""
        worker, self._worker = self._worker, None
        if worker is not None:
            worker.close()

    @property
    def last_plan(self) -> np.ndarray | None:
        """The plan in use as table poses (HORIZON - EXECUTED, 3), one per policy step: its
        rows from the one for the frame it was taken up at (the last repeated to keep the
        length) rolled through the simulator's dynamics from the state then
        (:func:`roll_plan`); None before the first plan."""
        return self._poses

    @property
    def plan(self) -> np.ndarray | None:
        """The joint actions (HORIZON, 4) of the plan in use, or None."""
        return self._plan

    def planning_stats(self) -> dict[str, Any]:
        """This episode's planning (:meth:`~cocarry.planners.background.CycleLog.summary`)."""
        d = self.diagnostics
        return d.summary(
            self.config.realtime,
            len(self._states) if self._scenario is not None else 1,
            FRAME,
            warmup_ms=self.warmup_ms,
            warm_started_cycles=d.warm_started,
            policy=self.config.kind,
            steps=self.config.steps,
        )

    # -- planning -----------------------------------------------------------------------

    def _request(self, frame: int) -> _Request:
        if self._scenario is None:  # act checks first; this narrows the type
            raise RuntimeError("CoPolicyPlanner: a planning request before reset(scenario)")
        obs, human = policy_inputs(self._states, self._human, self._scenario)
        warm = None
        if self.diffusion and self.config.warm_start and self._plan is not None:
            warm = shifted_plan(self._plan, (frame - self._plan_frame) // FRAME_STEP)
        return _Request(frame, obs, human if self.policy.uses_human_actions else None, warm)

    def _run_cycle(self, request: _Request) -> _Cycle:
        """One plan (on the worker thread in real time)."""
        kwargs: dict[str, Any] = {}
        if self.diffusion:
            kwargs = {"warm_start": request.warm, "steps": self.config.steps}
        plan = self.policy.sample(request.obs, request.human, self.rng, **kwargs)
        plan = np.asarray(plan, dtype=np.float64)
        if plan.shape != (HORIZON, ACTION_DIM) or not np.isfinite(plan).all():
            raise ValueError(
                f"{self.config.kind} policy returned a plan of shape {plan.shape} (or non-finite);"
                f" expected ({HORIZON}, {ACTION_DIM})"
            )
        return _Cycle(np.clip(plan, -1.0, 1.0), request.warm is not None)

    def _adopt(
        self, frame: int, cycle: _Cycle, seconds: float, now: int, state: np.ndarray
    ) -> None:
        """Use ``cycle``'s plan, made from the history at ``frame``, from frame ``now`` on;
        ``state`` is the state at ``now`` (where :attr:`last_plan` starts)."""
        plan = cycle.plan
        self._plan, self._plan_frame, self._adopted = plan, frame, frame
        rest = shifted_plan(plan, EXECUTED + (now - frame) // FRAME_STEP)
        self._poses = None if rest is None else roll_plan(state, rest[: HORIZON - EXECUTED])
        d = self.diagnostics
        d.record(seconds, FRAME_STEP * FRAME)
        d.warm_started += cycle.warm

    def _row(self, frame: int) -> np.ndarray | None:
        """The plan's joint action for ``frame`` (module docstring, "Alignment"), or None when
        there is no plan, its rows are used up, or (real time) it is older than
        ``max_plan_age_s``."""
        if self._plan is None:
            return None
        age = frame - self._plan_frame
        if self.config.realtime:
            self.diagnostics.plan_age_frames.append(age)
            if age > self.max_age_frames:
                return None
        i = EXECUTED + age // FRAME_STEP
        return self._plan[i] if i < len(self._plan) else None


def _load(config: CoPolicyConfig) -> JointPolicy:
    """The policy the config names, as a PartnerError naming ``model`` when it cannot be
    used."""
    from cocarry.models.checkpoint import CheckpointError

    spec = config.model if config.model is not None else config.kind
    try:
        policy = load_policy(spec)
    except (CheckpointError, OSError) as exc:
        raise PartnerError(f"{config.kind} option model={spec!r}: {exc}") from exc
    if policy.kind != config.kind:
        raise PartnerError(
            f"{config.kind} option model={spec!r}: it holds a {policy.kind!r} policy, "
            f"not {config.kind!r}"
        )
    return policy


def _warm_up(planner: CoPolicyPlanner) -> float:
    """Plan a few cycles on a scene of its own (first calls of torch's kernels), once per
    policy and process; returns the seconds it took (0 when already done)."""
    if planner.policy in _WARM:
        return 0.0
    _WARM.add(planner.policy)  # first: the probe below is a planner of the same policy
    start = time.perf_counter()
    scene = Scenario(
        table_init=np.array([300.0, 300.0, 0.0]),
        goal=np.array([900.0, 300.0]),
        obstacles=np.array([[600.0, 200.0]]),
        obstacle_sizes=np.array([[40.0, 40.0]]),
        name="warm-up",
    )
    config = replace(planner.config, realtime=False, partner_force="estimate")
    probe = CoPolicyPlanner(planner.role, np.random.default_rng(0), config, planner.policy)
    probe.reset(scene.to_dict())
    still = np.zeros(2)
    for frame in range(2 * FRAME_STEP + 1):  # two cycles: the second warm-started
        state = np.array([300.0 + frame, 300.0, 0.0, 30.0, 0.0, 0.0])
        probe.act(observation(frame * FRAME, frame, state, still))
    return time.perf_counter() - start


def _factory(kind: str, realtime: bool):
    def factory(role: str, rng: np.random.Generator, **options: Any) -> CoPolicyPlanner:
        if "kind" in options:
            raise PartnerError(f"{kind}: the policy kind is the partner's name, not an option")
        return CoPolicyPlanner(
            role, rng, CoPolicyConfig(**{"kind": kind, "realtime": realtime, **options})
        )

    mode = "plans on a worker thread, real time" if realtime else "act waits for every cycle"
    name = kind + ("" if realtime else "-offline")
    factory.__doc__ = f"Factory for the built-in partner ``{name}`` ({mode})."
    return factory


diffusion = _factory("diffusion", realtime=True)
diffusion_offline = _factory("diffusion", realtime=False)
diffusion_h = _factory("diffusion-h", realtime=True)
diffusion_h_offline = _factory("diffusion-h", realtime=False)
bc = _factory("bc", realtime=True)
bc_offline = _factory("bc", realtime=False)
