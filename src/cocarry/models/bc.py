"""The behaviour-cloning baseline of the Diffusion Co-Policy paper: an LSTM over the
observation history with a Gaussian-mixture head; conventions in
:mod:`cocarry.models.copolicy`.

:class:`BCNet` reads the :data:`~cocarry.models.copolicy.OBS_STEPS` normalised observations
(18 features each) with a one-layer LSTM and maps its last output to a mixture of
``bc_components`` diagonal Gaussians (:class:`torch.distributions.MixtureSameFamily`) over
the **joint** action of the current step, both ends' forces (4 values, normalised to [-1, 1]
by their training range like the diffusion policy's): predicting the human's end too makes it
fit the :class:`~cocarry.models.copolicy.JointPolicy` interface with real values, and its
robot part is the paper's baseline (a mixture's marginal is the mixture of the marginals).
Trained by the negative log-likelihood (:func:`batch_loss`).

:meth:`BCPolicy.sample` draws one joint action (component, then Gaussian, from the caller's
numpy Generator) and repeats it over the whole horizon, so row
:data:`~cocarry.models.copolicy.EXECUTED` is the action for now; ``warm_start`` and
``steps`` are accepted and ignored (nothing is denoised).
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import torch
from torch import distributions as D
from torch import nn

from cocarry.models.copolicy import (
    ACTION_DIM,
    EXECUTED,
    HORIZON,
    OBS_DIM,
    CheckpointPolicy,
    check_inputs,
    denormalize_actions,
)
from cocarry.models.policy_config import PolicyConfig

MIN_STD = 1e-3  # floor of each component's standard deviation (normalised units)


class BCNet(nn.Module):
    """Observations (B, OBS_STEPS, 18) -> a Gaussian mixture over the normalised joint action
    (B, 4) (module docstring)."""

    def __init__(self, hidden: int, components: int) -> None:
        super().__init__()
        self.components = components
        self.lstm = nn.LSTM(OBS_DIM, hidden, batch_first=True)
        self.head = nn.Linear(hidden, components * (1 + 2 * ACTION_DIM))

    def mixture_params(self, obs: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """Component logits (B, K), means (B, K, 4) and standard deviations (B, K, 4)."""
        out, _ = self.lstm(obs)
        p = self.head(out[:, -1]).reshape(len(obs), self.components, 1 + 2 * ACTION_DIM)
        logits, mean, raw_std = p[..., 0], p[..., 1 : 1 + ACTION_DIM], p[..., 1 + ACTION_DIM :]
        return logits, mean, nn.functional.softplus(raw_std) + MIN_STD

    def distribution(self, obs: torch.Tensor) -> D.MixtureSameFamily:
        logits, mean, std = self.mixture_params(obs)
        return D.MixtureSameFamily(
            D.Categorical(logits=logits), D.Independent(D.Normal(mean, std), 1)
        )


def make_net(config: PolicyConfig) -> BCNet:
    return BCNet(config.bc_hidden, config.bc_components)


def batch_loss(net: BCNet, batch: Mapping[str, torch.Tensor], gen: torch.Generator) -> torch.Tensor:
    """Per-window negative log-likelihood (B,) of the normalised joint action at
    :data:`~cocarry.models.copolicy.EXECUTED` of ``actions`` (B, HORIZON, 4) given ``obs``
    (``gen`` unused: the loss draws no noise)."""
    return -net.distribution(batch["obs"]).log_prob(batch["actions"][:, EXECUTED])


class BCPolicy(CheckpointPolicy):
    """A :class:`~cocarry.models.copolicy.JointPolicy` sampling the mixture (module
    docstring); ``normalization`` as :class:`~cocarry.models.diffusion.DiffusionPolicy`'s.
    ``warm_start`` and ``steps`` are accepted and ignored (it has no denoising)."""

    kind = "bc"
    uses_human_actions = False
    make_net = staticmethod(make_net)
    net: BCNet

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
        o, _ = check_inputs(self, obs, human_actions)
        o = (o - self.norm["obs_mean"]) / self.norm["obs_std"]
        with torch.inference_mode():
            logits, mean, std = self.net.mixture_params(torch.from_numpy(o[None]))
        probs = torch.softmax(logits[0].double(), dim=0).numpy()
        k = rng.choice(len(probs), size=n, p=probs / probs.sum())
        a = mean[0].numpy()[k] + std[0].numpy()[k] * rng.standard_normal((n, ACTION_DIM))
        a = denormalize_actions(np.clip(a, -1.0, 1.0), self.norm)
        return np.repeat(np.clip(a, -1.0, 1.0)[:, None], HORIZON, axis=1).astype(np.float32)
