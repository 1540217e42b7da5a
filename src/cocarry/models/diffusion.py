"""The Diffusion Co-Policy (Ng, Liu, Kennedy 2023) on a CPU: a denoiser of joint action
sequences conditioned on the recent observations (``diffusion``) and also on the human's
recent forces (``diffusion-h``); conventions in :mod:`cocarry.models.copolicy`.

Denoiser choice: a small causal Transformer (the paper's family, 8 layers x 256 there), which
trained and sampled faster here than a 1-D FiLM U-Net and than a wider Transformer (the
timings: ``docs/experiments.md``, 2026-12-16).

:class:`Denoiser` (the Diffusion Policy's ``TransformerForDiffusion``, smaller): the noisy
sequence's :data:`~cocarry.models.copolicy.HORIZON` action tokens (a linear embedding plus a
learned position) pass a Transformer decoder that is causal over the horizon and attends to
a memory of 1 + :data:`~cocarry.models.copolicy.OBS_STEPS` tokens: the diffusion timestep
(sinusoidal embedding) and one per observation step (its 18 features, plus the 2 human forces
for ``diffusion-h``), mixed by an MLP. It predicts the noise (epsilon).

Training (:func:`batch_loss`): ``diffusers``' :class:`~diffusers.DDPMScheduler`, 100 steps,
``squaredcos_cap_v2``; per window a uniform timestep and Gaussian noise from the caller's
generator; the loss is the mean squared error of the predicted noise.

Sampling (:class:`DiffusionPolicy`): :class:`~diffusers.DDIMScheduler` (deterministic, eta
0) over the same 100-step schedule with ``trailing`` spacing, so that even 1 step starts from
pure noise at t = 99; ``steps`` (default the config's ``sample_steps``) denoising steps from
noise drawn from the caller's numpy Generator. A ``warm_start`` plan is normalised, noised
(the same Generator) to the timestep where the last ``ceil(warm_fraction * steps)`` steps
begin, and denoised over those only. Normalisation: observations standardised (mean, std),
actions mapped to [-1, 1] by their training range (min, max), both stored in the checkpoint;
predicted sequences are clipped to [-1, 1] in both spaces.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Mapping
from typing import Any

import numpy as np
import torch
from diffusers import DDIMScheduler, DDPMScheduler
from torch import nn

from cocarry.models.copolicy import (
    ACTION_DIM,
    HORIZON,
    HUMAN_DIM,
    OBS_DIM,
    OBS_STEPS,
    CheckpointPolicy,
    check_inputs,
    denormalize_actions,
    normalize_actions,
)
from cocarry.models.policy_config import PolicyConfig

TRAIN_STEPS = 100
BETA_SCHEDULE = "squaredcos_cap_v2"


def train_scheduler() -> Any:
    """The training noise schedule (module docstring)."""
    return DDPMScheduler(
        num_train_timesteps=TRAIN_STEPS,
        beta_schedule=BETA_SCHEDULE,
        prediction_type="epsilon",
        clip_sample=True,
    )


def sample_scheduler(steps: int) -> Any:
    """A DDIM scheduler over the training schedule, set to ``steps`` denoising steps."""
    sched: Any = DDIMScheduler(
        num_train_timesteps=TRAIN_STEPS,
        beta_schedule=BETA_SCHEDULE,
        prediction_type="epsilon",
        clip_sample=True,
        set_alpha_to_one=True,
        timestep_spacing="trailing",
    )
    sched.set_timesteps(steps)
    return sched


def _timestep_embedding(t: torch.Tensor, dim: int) -> torch.Tensor:
    half = dim // 2
    freqs = torch.exp(-math.log(10000.0) * torch.arange(half, dtype=torch.float32) / (half - 1))
    angles = t.float()[:, None] * freqs[None]
    return torch.cat([angles.sin(), angles.cos()], dim=-1)


class Denoiser(nn.Module):
    """Predicts the noise of a noisy normalised action sequence (B, HORIZON, 4) at diffusion
    timesteps (B,) given conditioning tokens (B, OBS_STEPS, cond_dim) (module docstring)."""

    def __init__(self, cond_dim: int, d_model: int, layers: int, heads: int, dropout: float):
        super().__init__()
        self.d_model = d_model
        self.action_in = nn.Linear(ACTION_DIM, d_model)
        self.action_pos = nn.Parameter(torch.zeros(1, HORIZON, d_model))
        self.cond_in = nn.Linear(cond_dim, d_model)
        self.cond_pos = nn.Parameter(torch.zeros(1, 1 + OBS_STEPS, d_model))
        self.cond_mix = nn.Sequential(
            nn.Linear(d_model, 4 * d_model), nn.Mish(), nn.Linear(4 * d_model, d_model)
        )
        layer = nn.TransformerDecoderLayer(
            d_model, heads, 4 * d_model, dropout=dropout, batch_first=True, norm_first=True
        )
        self.decoder = nn.TransformerDecoder(layer, layers)
        self.norm = nn.LayerNorm(d_model)
        self.out = nn.Linear(d_model, ACTION_DIM)
        causal = torch.triu(torch.full((HORIZON, HORIZON), float("-inf")), diagonal=1)
        self.register_buffer("causal_mask", causal, persistent=False)
        nn.init.normal_(self.action_pos, std=0.02)
        nn.init.normal_(self.cond_pos, std=0.02)

    def forward(self, x: torch.Tensor, t: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        time = _timestep_embedding(t, self.d_model)[:, None]
        memory = self.cond_mix(torch.cat([time, self.cond_in(cond)], dim=1) + self.cond_pos)
        h = self.action_in(x) + self.action_pos
        h = self.decoder(h, memory, tgt_mask=self.causal_mask, tgt_is_causal=True)
        return self.out(self.norm(h))


def cond_dim(kind: str) -> int:
    """Conditioning values per observation step of ``kind``."""
    return OBS_DIM + (HUMAN_DIM if kind == "diffusion-h" else 0)


def make_net(config: PolicyConfig) -> Denoiser:
    return Denoiser(
        cond_dim(config.model), config.d_model, config.layers, config.heads, config.dropout
    )


def condition(obs: torch.Tensor, human: torch.Tensor | None) -> torch.Tensor:
    """The conditioning tokens: normalised observations (B, OBS_STEPS, 18), with the human
    forces (B, OBS_STEPS, 2) appended for ``diffusion-h``."""
    return obs if human is None else torch.cat([obs, human], dim=-1)


def batch_loss(
    net: Denoiser,
    scheduler: Any,
    batch: Mapping[str, torch.Tensor],
    gen: torch.Generator,
) -> torch.Tensor:
    """Per-window noise-prediction squared error (B,) of a batch of normalised ``obs``,
    ``actions`` (B, HORIZON, 4) and, for ``diffusion-h``, ``human``; noise and timesteps drawn
    from ``gen``."""
    actions = batch["actions"]
    noise = torch.randn(actions.shape, generator=gen)
    t = torch.randint(0, TRAIN_STEPS, (len(actions),), generator=gen)
    noisy = scheduler.add_noise(actions, noise, t)
    pred = net(noisy, t, condition(batch["obs"], batch.get("human")))
    return ((pred - noise) ** 2).mean(dim=(1, 2))


class DiffusionPolicy(CheckpointPolicy):
    """A :class:`~cocarry.models.copolicy.JointPolicy` sampling the denoiser (module
    docstring). ``normalization``: float32 arrays ``obs_mean``, ``obs_std`` (18,) and
    ``act_min``, ``act_max`` (4,). Thread-safe: sampling keeps no state besides one DDIM
    scheduler per step count, made once under a lock."""

    make_net = staticmethod(make_net)
    net: Denoiser

    def __init__(
        self,
        net: Denoiser,
        config: PolicyConfig,
        normalization: Mapping[str, np.ndarray],
        meta: Mapping[str, Any] | None = None,
    ) -> None:
        super().__init__(net, config, normalization, meta)
        self.kind = config.model
        self.uses_human_actions = self.kind == "diffusion-h"
        self._schedulers: dict[int, Any] = {}  # diffusers ships no types
        self._lock = threading.Lock()

    def _scheduler(self, steps: int) -> Any:
        with self._lock:
            if steps not in self._schedulers:
                self._schedulers[steps] = sample_scheduler(steps)
            return self._schedulers[steps]

    def sample_many(
        self,
        obs: np.ndarray,
        human_actions: np.ndarray | None,
        rng: np.random.Generator,
        n: int,
        *,
        warm_start: np.ndarray | None = None,
        steps: int | None = None,
    ) -> np.ndarray:
        o, h = check_inputs(self, obs, human_actions)
        steps = self.config.sample_steps if steps is None else int(steps)
        if steps < 1:
            raise ValueError(f"steps must be >= 1, got {steps}")
        sched = self._scheduler(steps)
        timesteps = sched.timesteps
        o = (o - self.norm["obs_mean"]) / self.norm["obs_std"]
        cond = condition(
            torch.from_numpy(o).expand(n, -1, -1),
            None if h is None else torch.from_numpy(h).expand(n, -1, -1),
        )
        noise = torch.from_numpy(rng.standard_normal((n, HORIZON, ACTION_DIM)).astype(np.float32))
        if warm_start is None:
            x = noise
        else:
            plan = np.asarray(warm_start, dtype=np.float32)
            if plan.shape != (HORIZON, ACTION_DIM):
                raise ValueError(
                    f"warm_start must have shape ({HORIZON}, {ACTION_DIM}), got {plan.shape}"
                )
            start = steps - math.ceil(self.config.warm_fraction * steps)
            timesteps = timesteps[start:]
            clean = np.clip(normalize_actions(plan, self.norm), -1.0, 1.0).astype(np.float32)
            x = sched.add_noise(torch.from_numpy(clean).expand(n, -1, -1), noise, timesteps[:1])
        with torch.inference_mode():
            for t in timesteps:
                eps = self.net(x, t.repeat(n), cond)
                x = sched.step(eps, t, x).prev_sample
        out = denormalize_actions(x.clamp(-1.0, 1.0).numpy(), self.norm)
        return np.clip(out, -1.0, 1.0)
