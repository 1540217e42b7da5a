"""Sampled plans against ground-truth demonstrations (the paper's Table I protocol).

At start times every ``start_every`` frames along each test demonstration (from the first
frame with a full history to the last with a full horizon), a plan source sees the poses up
to the start, samples ``n_samples`` futures over ``horizon_frames``, and the futures are
compared with what the demonstrators actually did:

- L2: per start, the summed per-step distance in (x, y, theta) averaged over the samples;
  reported as the mean (and std) over starts;
- Frechet distance: between Gaussians fitted to all sampled futures and to all true futures
  of the split (each future flattened to one vector), overall and for x, y, theta
  separately, in units of 10^3;
- variance: temporal variance per dimension averaged over the sampled futures (and the same
  for the true futures, for reference).

Headings are made continuous along each future and brought within pi of the heading at the
start, so a turn through theta = 0 is not a jump of 2 pi.

A plan source is anything with a ``name``, a ``frame_step`` (simulator frames between its
plan poses), a ``history_frames`` (how much past it wants) and
``plans(history, scenario, n, horizon, rng) -> (n, horizon, 3)`` -- the VRNN
(:class:`VRNNPlans`), the RRT baseline (:class:`RRTPlans`) and the joint co-policies
(:class:`CoPolicyPlans`). ``history`` holds the poses (M, 3) up to the start; a source with a
true ``wants_actions`` gets :func:`history_rows` instead (M, 10): each state and the joint
action that led to it.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from cocarry.data.episode import Episode
from cocarry.eval.figures import FuturesPanel
from cocarry.eval.metrics import (
    DIM_NAMES,
    FD_UNIT,
    frechet_distance,
    frechet_per_dim,
    l2_distance,
    temporal_variance,
    unwrap_headings,
)
from cocarry.models.copolicy import EXECUTED, FRAME_STEP, OBS_STEPS, JointPolicy
from cocarry.models.motion import MotionModel
from cocarry.planners.copolicy import policy_inputs, shifted_plan
from cocarry.sim.batch import BatchSim
from cocarry.sim.geometry import as_packed
from cocarry.sim.scenario import Scenario


class PlanSource(Protocol):
    name: str
    frame_step: int
    history_frames: int

    def plans(
        self,
        history: np.ndarray,
        scenario: Scenario,
        n: int,
        horizon: int,
        rng: np.random.Generator,
    ) -> np.ndarray:
        """(n, horizon, 3) poses at frames frame_step, 2 frame_step, ... after the last
        history pose; ``history`` (M, 3) holds the poses up to now at the simulator's rate."""
        ...


class VRNNPlans:
    """The VRNN motion model as a plan source."""

    def __init__(self, model: MotionModel, name: str = "vrnn") -> None:
        self.model = model
        self.name = name
        self.frame_step = model.frame_skip
        self.history_frames = model.history_steps * model.frame_skip

    def plans(
        self,
        history: np.ndarray,
        scenario: Scenario,
        n: int,
        horizon: int,
        rng: np.random.Generator,
    ) -> np.ndarray:
        return self.model.rollout(history, scenario, n, horizon, rng=rng)


@dataclass
class PlanEvaluation:
    summary: dict[str, Any]
    panels: list[FuturesPanel] = field(default_factory=list)


def history_rows(ep: Episode) -> np.ndarray:
    """(T + 1, 10): each state of ``ep`` [x, y, theta, vx, vy, omega] and the joint action
    [robot fx, fy, human fx, fy] applied in the frame before it (zeros for the first)."""
    return np.hstack([ep.all_states, np.vstack([np.zeros((1, 4)), ep.actions])])


def start_frames(n_frames: int, history: int, horizon: int, every: int) -> list[int]:
    """Start frames t with ``history`` frames before and ``horizon`` after (poses 0..n-1)."""
    return list(range(history, n_frames - horizon, every))


def evaluate_plans(
    source: PlanSource,
    episodes: Sequence[Episode],
    *,
    n_samples: int = 16,
    horizon_frames: int = 90,
    start_every: int = 30,
    seed: int = 0,
    figure_maps: int = 4,
    names: Sequence[str] | None = None,
) -> PlanEvaluation:
    """Run the protocol (module docstring) over ``episodes``; ``names`` label them in the
    per-episode results (default: their scenario names)."""
    step = int(source.frame_step)
    if n_samples < 2 or horizon_frames < step or horizon_frames % step:
        raise ValueError(
            f"need n_samples >= 2 and horizon_frames a positive multiple of the source's frame "
            f"step {step}; got n_samples={n_samples}, horizon_frames={horizon_frames}"
        )
    if start_every < 1:
        raise ValueError(f"start_every must be >= 1, got {start_every}")
    horizon = horizon_frames // step
    rng = np.random.default_rng(seed)
    started = time.monotonic()
    all_futures, all_truths, l2s, per_episode = [], [], [], []
    panels: list[FuturesPanel] = []
    shown: set[str] = set()
    for i, ep in enumerate(episodes):
        poses = ep.poses
        rows = history_rows(ep) if getattr(source, "wants_actions", False) else poses
        starts = start_frames(len(poses), source.history_frames, horizon_frames, start_every)
        ep_l2, hists, futs = [], [], []
        for t in starts:
            history = rows[max(0, t - source.history_frames) : t + 1]
            futures = np.asarray(
                source.plans(history, ep.scenario, n_samples, horizon, rng), dtype=np.float64
            )
            if futures.shape != (n_samples, horizon, 3) or not np.isfinite(futures).all():
                raise ValueError(
                    f"plan source {source.name!r} returned {futures.shape} (or non-finite) plans; "
                    f"expected ({n_samples}, {horizon}, 3)"
                )
            truth = unwrap_headings(poses[t + step : t + horizon_frames + 1 : step], poses[t, 2])
            futures = unwrap_headings(futures, poses[t, 2])
            ep_l2.append(l2_distance(futures, truth))
            all_futures.append(futures)
            all_truths.append(truth)
            hists.append(history[:, :3])
            futs.append(futures)
        label = names[i] if names is not None else ep.scenario_name
        per_episode.append(
            {
                "episode": label,
                "scenario": ep.scenario_name,
                "starts": len(starts),
                "l2": float(np.mean(ep_l2)) if ep_l2 else None,
            }
        )
        l2s += ep_l2
        if starts and len(panels) < figure_maps and ep.scenario_name not in shown:
            shown.add(ep.scenario_name)
            pick = np.unique(np.linspace(0, len(starts) - 1, min(3, len(starts))).astype(int))
            panels.append(
                FuturesPanel(
                    ep.scenario,
                    poses,
                    [hists[j] for j in pick],
                    [futs[j][:8] for j in pick],
                    title=f"{label} ({source.name})",
                )
            )
    if len(all_truths) < 2:
        raise ValueError(
            f"only {len(all_truths)} start times fit (episodes need {source.history_frames} + "
            f"{horizon_frames} frames); need at least 2"
        )
    fut, tru = np.concatenate(all_futures), np.stack(all_truths)
    summary = {
        "source": source.name,
        "episodes": len(episodes),
        "starts": len(all_truths),
        "n_samples": n_samples,
        "horizon_frames": horizon_frames,
        "frame_step": step,
        "start_every": start_every,
        "seed": seed,
        "l2": float(np.mean(l2s)),
        "l2_std": float(np.std(l2s)),
        "fd_1e3": frechet_distance(fut, tru) / FD_UNIT,
        "fd_1e3_per_dim": dict(
            zip(DIM_NAMES, (frechet_per_dim(fut, tru) / FD_UNIT).tolist(), strict=True)
        ),
        "variance": dict(zip(DIM_NAMES, temporal_variance(fut).tolist(), strict=True)),
        "variance_truth": dict(zip(DIM_NAMES, temporal_variance(tru).tolist(), strict=True)),
        "per_episode": per_episode,
        "wall_s": time.monotonic() - started,
    }
    return PlanEvaluation(summary, panels)


class RRTPlans:
    """Centralized RRT as a plan source: ``n`` independent RRT solutions from the current pose,
    travelled at the history's speed (:func:`cocarry.planners.ompl_search.rrt_plans`). Each
    search is capped by validity checks, not time, so the numbers depend only on the seed. Give
    it the VRNN's ``history_frames`` so both are evaluated at the same start times, and its
    ``frame_skip`` as ``frame_step`` so both are scored at the same frames (L2 sums, and FD
    compares, one term per plan pose: plans of a coarser model must not be compared with
    denser ones)."""

    def __init__(
        self,
        name: str = "rrt-central",
        max_checks: int = 20_000,
        history_frames: int = 30,
        frame_step: int = 1,
    ) -> None:
        self.name = name
        self.frame_step = int(frame_step)
        self.history_frames = history_frames
        self.max_checks = max_checks

    def plans(
        self,
        history: np.ndarray,
        scenario: Scenario,
        n: int,
        horizon: int,
        rng: np.random.Generator,
    ) -> np.ndarray:
        """(n, horizon, 3): every ``frame_step``-th pose of plans over horizon * frame_step
        frames."""
        from cocarry.planners.ompl_search import rrt_plans

        k = self.frame_step
        return rrt_plans(history, scenario, n, horizon * k, rng, max_checks=self.max_checks)[
            :, k - 1 :: k
        ]


class CoPolicyPlans:
    """A joint co-policy (:mod:`cocarry.models.copolicy`) as a plan source: from each start it
    holds both ends and carries the table in closed loop through the simulator
    (:class:`~cocarry.sim.batch.BatchSim`, obstacles not stopping it) for the horizon, a
    fresh plan every ``FRAME_STEP`` frames whose "now" row is applied for those frames, as the
    planner does (:mod:`cocarry.planners.copolicy`, warm-started from the shifted previous
    plan unless ``warm_start`` is false; ``steps`` denoising steps, default the checkpoint's),
    ``n`` samples; poses at every policy step, so ``frame_step`` is ``FRAME_STEP``. Before the
    start the policy sees the demonstration's states and (``diffusion-h``) its human forces
    (``wants_actions``), after it its own. Give it the VRNN's ``history_frames`` to start at
    the same frames as the VRNN and its RRT."""

    wants_actions = True

    def __init__(
        self,
        policy: JointPolicy,
        name: str,
        history_frames: int = 30,
        steps: int | None = None,
        warm_start: bool = True,
    ) -> None:
        self.policy = policy
        self.name = name
        self.frame_step = FRAME_STEP
        self.history_frames = max(int(history_frames), OBS_STEPS * FRAME_STEP)
        self.options: dict[str, Any] = {} if policy.kind == "bc" else {"steps": steps}
        self.warm_start = warm_start and policy.kind != "bc"

    def plans(
        self,
        history: np.ndarray,
        scenario: Scenario,
        n: int,
        horizon: int,
        rng: np.random.Generator,
    ) -> np.ndarray:
        """(n, horizon, 3) poses after each of ``horizon`` policy steps from the last state of
        ``history`` (:func:`history_rows`). Sampling runs on one torch thread: one plan at a
        time gains nothing from more, and on a busy machine their waiting costs many times
        the plan (the setting is restored afterwards)."""
        import torch

        threads = torch.get_num_threads()
        torch.set_num_threads(1)
        try:
            return self._closed_loop(
                np.asarray(history, dtype=np.float64), scenario, n, horizon, rng
            )
        finally:
            torch.set_num_threads(threads)

    def _closed_loop(
        self, rows: np.ndarray, scenario: Scenario, n: int, horizon: int, rng: np.random.Generator
    ) -> np.ndarray:
        states = [list(rows[:, :6]) for _ in range(n)]
        human = [list(rows[1:, 8:10]) for _ in range(n)]
        sim = BatchSim(as_packed(scenario), n)
        scene_of = np.zeros(n, dtype=np.int64)
        state = np.repeat(rows[-1:, :6], n, axis=0)
        plans: list[np.ndarray | None] = [None] * n
        out = np.empty((n, horizon, 3))
        for k in range(horizon):
            joint = np.empty((n, 4))
            for i in range(n):
                obs, h = policy_inputs(states[i], human[i], scenario)
                prev = plans[i]
                warm = shifted_plan(prev, 1) if self.warm_start and prev is not None else None
                plans[i] = plan = self.policy.sample(obs, h, rng, warm_start=warm, **self.options)
                joint[i] = np.clip(plan[EXECUTED], -1.0, 1.0)
            for _ in range(FRAME_STEP):
                state = sim.advance(state, joint, scene_of).state.copy()
                for i in range(n):
                    states[i].append(state[i])
                    human[i].append(joint[i, 2:])
            out[:, k] = state[:, :3]
        return out
