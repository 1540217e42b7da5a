"""The motion model as planners use it: sample future poses from a history of poses.

``MotionModel.rollout(history, scenario, n, horizon)`` encodes a history given at the
simulator's rate and samples ``n`` futures in one batched pass. For receding-horizon planning
at 30 Hz, :class:`IncrementalState` keeps the encoding up to date with one recurrent step per
new pose instead of re-encoding the whole window every frame.

Time base. A model with ``frame_skip`` k takes one step per k simulator frames: histories are
subsampled to every k-th pose counted back from the newest, at most ``history`` (H) steps are
encoded (H * k + 1 poses, the paper's "running queue of the past 30 steps" at k = 1), and
``horizon`` counts model steps, so future pose j lies (j + 1) * k frames after the newest
observation.

Randomness: pass ``rng`` (a numpy Generator or seed) or the standard-normal ``noise``
(n, horizon, z) itself; the same noise gives the same futures.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from cocarry.models import features as feat
from cocarry.models.inference import FastVRNN, ar1_filter
from cocarry.models.vrnn import VRNN
from cocarry.sim.scenario import Scenario


@dataclass(frozen=True)
class Context:
    """An encoded history: GRU state (L, r) float32, the newest pose [x, y, theta] and the
    last model step's change [dx, dy, d cos, d sin] (0 without one)."""

    h: np.ndarray
    pose: np.ndarray
    change: np.ndarray
    steps: int  # model steps (pose changes) the state has seen

    @property
    def state(self) -> np.ndarray:
        """[x, y, cos theta, sin theta, last change], where rollouts start."""
        x, y, th = self.pose
        return np.concatenate([[x, y, np.cos(th), np.sin(th)], self.change])


def _as_poses(history: np.ndarray) -> np.ndarray:
    poses = np.asarray(history, dtype=np.float64)
    if poses.ndim != 2 or poses.shape[1] < 3 or len(poses) < 1:
        raise ValueError(f"history must be poses of shape (M >= 1, 3+), got {poses.shape}")
    if not np.isfinite(poses[:, :3]).all():
        raise ValueError("history has non-finite poses")
    return poses[:, :3]


class MotionModel:
    """A trained VRNN ready for sampling. ``meta`` is the checkpoint's free-form record
    (training data, epochs, losses); ``threads`` caps the threads a rollout uses."""

    def __init__(
        self, net: VRNN, meta: Mapping[str, Any] | None = None, threads: int | None = None
    ) -> None:
        self.net = net.eval()
        self.config = net.config
        self.meta = dict(meta or {})
        self.engine = FastVRNN(net, threads)

    @property
    def frame_skip(self) -> int:
        return self.config.frame_skip

    @property
    def history_steps(self) -> int:
        """H: model steps of history encoded before a rollout."""
        return self.config.history

    @property
    def z_dim(self) -> int:
        return self.config.z_dim

    def history_features(self, history: np.ndarray, scenario: Scenario) -> np.ndarray:
        """(N <= H, 8) raw features of the encoded part of a simulator-rate history."""
        poses = feat.subsample(_as_poses(history), self.frame_skip)[-(self.history_steps + 1) :]
        if len(poses) < 2:
            return np.zeros((0, feat.N_FEATURES))
        return self.step_features(poses, scenario)

    def step_features(self, poses: np.ndarray, scenario: Scenario) -> np.ndarray:
        """(N, 8) model inputs of the N model steps between poses (N + 1, 3): this model's
        feature convention (:func:`.features.step_features`; another architecture may differ)."""
        return feat.step_features(poses, scenario)

    def encode(self, history: np.ndarray, scenario: Scenario) -> Context:
        """Encode (from zeros) the last H model steps of ``history`` (M, 3) poses."""
        poses = _as_poses(history)
        x = self.history_features(poses, scenario)
        h = self.engine.zero_state(1)
        if len(x):
            self.engine.advance(h, x)
        change = x[-1, : feat.N_TARGETS] if len(x) else np.zeros(feat.N_TARGETS)
        return Context(h=h[:, 0].copy(), pose=poses[-1].copy(), change=change, steps=len(x))

    def noise(
        self,
        n_samples: int,
        horizon: int,
        rng: np.random.Generator | int | None = None,
        noise: np.ndarray | None = None,
        correlation: float = 0.0,
    ) -> np.ndarray:
        """The (n, horizon, z) standard-normal draws of a rollout: ``noise`` checked, or drawn
        from ``rng``.

        ``correlation`` rho in [0, 1] makes each draw an AR(1) process along the horizon,
        e_t = rho e_(t-1) + sqrt(1 - rho^2) w_t, still standard normal at every step. The model
        itself samples independent latents (rho = 0); their effects then average out over a
        horizon, and the futures stay close together. Holding a latent for a while lets it act
        like a persistent intent, which spreads the futures over the ways the team might go
        (the planner's default 0.9 and its reason: ``docs/experiments.md``)."""
        shape = (int(n_samples), int(horizon), self.z_dim)
        if n_samples < 1 or horizon < 1:
            raise ValueError(f"n_samples and horizon must be >= 1, got {n_samples}, {horizon}")
        if not 0.0 <= correlation <= 1.0:
            raise ValueError(f"noise correlation must be in [0, 1], got {correlation!r}")
        if noise is not None:
            noise = np.asarray(noise, dtype=np.float32)
            if noise.shape != shape:
                raise ValueError(f"noise must have shape {shape}, got {noise.shape}")
            return noise
        if rng is None:
            raise ValueError("rollout needs rng (a numpy Generator or seed) or explicit noise")
        draws = np.random.default_rng(rng).standard_normal(shape, dtype=np.float32)
        if correlation > 0.0:  # the recurrence in place, in float32 (one compiled loop)
            ar1_filter(draws, np.float32(correlation), np.float32(math.sqrt(1.0 - correlation**2)))
        return draws

    def rollout_from(
        self,
        context: Context,
        scenario: Scenario,
        n_samples: int,
        horizon: int,
        *,
        rng: np.random.Generator | int | None = None,
        noise: np.ndarray | None = None,
    ) -> np.ndarray:
        """(n, horizon, 3) future poses [x, y, theta] sampled from an encoded context."""
        eps = self.noise(n_samples, horizon, rng, noise)
        out = self.engine.rollout(context.h, context.state, scenario.goal, scenario.obstacles, eps)
        return out.astype(np.float64)

    def rollout(
        self,
        history: np.ndarray,
        scenario: Scenario,
        n_samples: int,
        horizon: int,
        *,
        rng: np.random.Generator | int | None = None,
        noise: np.ndarray | None = None,
    ) -> np.ndarray:
        """(n, horizon, 3) future poses after the simulator-rate ``history`` (M, 3)."""
        return self.rollout_from(
            self.encode(history, scenario), scenario, n_samples, horizon, rng=rng, noise=noise
        )

    def rollout_torch(
        self,
        history: np.ndarray,
        scenario: Scenario,
        n_samples: int,
        horizon: int,
        *,
        rng: np.random.Generator | int | None = None,
        noise: np.ndarray | None = None,
    ) -> np.ndarray:
        """:meth:`rollout` through the PyTorch module: the reference the fast path is tested
        against, slower than it (``benchmarks/bench_model.py``)."""
        poses = _as_poses(history)
        eps = torch.from_numpy(self.noise(n_samples, horizon, rng, noise))
        x = torch.as_tensor(self.history_features(poses, scenario), dtype=torch.float32)
        h = self.net.encode(x[None]) if len(x) else self.net.zero_state(1)
        th = poses[-1, 2]
        change = x[-1, : feat.N_TARGETS] if len(x) else torch.zeros(feat.N_TARGETS)
        state = torch.cat(
            [torch.tensor([poses[-1, 0], poses[-1, 1], np.cos(th), np.sin(th)]), change.double()]
        )
        state = state.float()[None]
        with torch.no_grad():
            out = self.net.poses(
                self.net.free_run(
                    [h_l.expand(len(eps), -1) for h_l in h],
                    state.expand(len(eps), -1),
                    torch.as_tensor(scenario.goal, dtype=torch.float32),
                    torch.as_tensor(scenario.obstacles, dtype=torch.float32).reshape(-1, 2),
                    eps,
                )
            )
        return out.double().numpy()

    def incremental(self, scenario: Scenario) -> IncrementalState:
        return IncrementalState(self, scenario)


class IncrementalState:
    """The encoding of the last H model steps, updated as poses arrive one frame at a time.

    An RNN cannot forget its oldest input, so the window is kept exact by running one
    encoding per start frame: each pose advances the (at most H) encodings that are in phase
    with it by one step, all in one batched call, and the one that has just seen H steps is
    the window's state; its slot then starts afresh from the new pose. The result equals
    ``model.encode(all poses so far)`` (up to float rounding); before H * k frames have been
    seen it is the encoding of everything seen so far. Cost per frame: one recurrent step for
    a batch of H.
    """

    def __init__(self, model: MotionModel, scenario: Scenario) -> None:
        self.model = model
        self.scenario = scenario
        self._k = model.frame_skip
        self._slots = model.history_steps * self._k
        self.reset()

    def reset(self) -> None:
        self._h = self.model.engine.zero_state(self._slots)
        self._recent: list[np.ndarray] = []  # the last k + 1 poses
        self._change = np.zeros(feat.N_TARGETS)  # of the last model step
        self._frame = -1
        self._context: Context | None = None

    @property
    def frames_seen(self) -> int:
        return self._frame + 1

    @property
    def context(self) -> Context:
        """The encoded window ending at the newest pose."""
        if self._context is None:
            raise ValueError("IncrementalState: observe at least one pose before rolling out")
        return self._context

    def observe(self, pose: np.ndarray) -> None:
        """Add the pose [x, y, theta] of the next simulator frame."""
        pose = _as_poses(np.asarray(pose, dtype=np.float64).reshape(1, -1))[0].copy()
        t = self._frame = self._frame + 1
        k, n_slots = self._k, self._slots
        self._recent = (self._recent + [pose])[-(k + 1) :]
        if t >= k:
            x = self.model.step_features(np.stack([self._recent[0], pose]), self.scenario)
            self._change = x[0, : feat.N_TARGETS]
            starts = np.arange(t - k, max(t - n_slots, 0) - 1, -k)  # encodings in phase with t
            idx = starts % n_slots
            h = np.ascontiguousarray(self._h[:, idx])
            self.model.engine.advance(h, x)
            self._h[:, idx] = h
        oldest = t - n_slots if t >= n_slots else t % k  # the in-phase encoding with most steps
        steps = (t - oldest) // k
        self._context = Context(
            h=self._h[:, oldest % n_slots].copy(), pose=pose, change=self._change, steps=steps
        )
        self._h[:, t % n_slots] = 0.0  # a new encoding starts at this frame

    def rollout(
        self,
        n_samples: int,
        horizon: int,
        *,
        rng: np.random.Generator | int | None = None,
        noise: np.ndarray | None = None,
    ) -> np.ndarray:
        """(n, horizon, 3) futures after the newest pose (see :meth:`MotionModel.rollout`)."""
        return self.model.rollout_from(
            self.context, self.scenario, n_samples, horizon, rng=rng, noise=noise
        )
