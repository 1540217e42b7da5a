"""The VRNN motion model (Chung et al. 2015, as used by the paper) in PyTorch.

One step tau, with h the top GRU layer's state after step tau - 1 and x_tau the step's eight
features (:mod:`.features`), standardised:

- feature extractors phi_x(x_tau), phi_z(z_tau): 2-layer MLPs of ``embed_hidden`` (64);
- prior p(z_tau | h) and posterior q(z_tau | phi_x, h): a 2-layer MLP (prior: 64 units,
  encoder: ``coder_hidden`` = 128) followed by the mean and log-variance heads (size 6 each,
  stored as one linear layer of 12 outputs);
- decoder p(dx_tau | phi_z, h): 2-layer MLP of 128, then a linear layer to the 4 standardised
  values that give the change [dx, dy, d cos, d sin] of step tau -- the change that follows
  the history h holds. With ``residual`` (the default) they are the change *of the change*,
  dx_tau - dx_{tau-1}: a skip connection in output space, so an untrained decoder already
  extrapolates at constant velocity and the network learns what the history does not
  predict. Without it (the paper's literal form) the network must first learn to carry dx
  through the GRU, and short trainings end worse than a constant-velocity guess
  (``docs/experiments.md``);
- recurrence: a stack of GRU cells (2 x 64) fed [phi_x, phi_z]; the state starts at zeros.

Training is teacher-forced over whole windows (the per-step ELBO: weighted squared error of
the standardised target plus beta times KL(q || p), see :mod:`.training`; in residual form
the first step of a window, whose previous change is not in the window, only provides
context); its sequential part, posterior to GRU, runs in the kernels of :mod:`.bptt`,
the rest on the whole window at once. Optionally (:meth:`VRNN.rollout_terms`) each window is
also rolled out from its first H steps as prediction does, and the error of that free run
trained on too. Prediction encodes the observed history with the
posterior (its mean, so the context is deterministic) and then rolls out from the prior,
decoding a change, integrating the pose and recomputing that pose's ego features each step.

The module also holds the feature and target standardisation (buffers fitted on the training
split), so a checkpoint's ``state_dict`` carries them.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import asdict, dataclass, fields
from typing import Any

import numpy as np
import torch
from torch import nn

from cocarry.models import bptt, layers
from cocarry.models import features as feat

ROLLOUT_SCORES = ("squared", "energy")  # TrainConfig.rollout_score (see VRNN.rollout_terms)
# the position error's unit in the free-running loss (px): a 10 px error weighs as much as a
# predicted change one standard deviation off
ROLLOUT_POSITION_PX = 10.0


@dataclass(frozen=True)
class VRNNConfig:
    """Architecture and window geometry. ``history`` (H) and ``length`` (T) count model
    steps, each ``frame_skip`` simulator frames long (at skip 3, H = 30 is 3 s of history)."""

    x_dim: int = feat.N_FEATURES
    y_dim: int = feat.N_TARGETS
    z_dim: int = 6
    embed_hidden: int = 64
    coder_hidden: int = 128
    rnn_hidden: int = 64
    rnn_layers: int = 2
    history: int = 30
    length: int = 120
    frame_skip: int = 1
    residual: bool = True

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if f.name == "residual":
                if not isinstance(value, bool):
                    raise ValueError(
                        f"model config 'residual' must be true or false, got {value!r}"
                    )
            elif isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(
                    f"model config {f.name!r} must be a positive integer, got {value!r}"
                )
        if self.history >= self.length:
            raise ValueError(
                f"model config: history ({self.history}) must be shorter than "
                f"length ({self.length})"
            )

    def to_dict(self) -> dict[str, int | bool]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], where: str = "model config") -> VRNNConfig:
        known = {f.name for f in fields(cls)}
        unknown, missing = sorted(set(data) - known), sorted(known - set(data))
        if unknown:
            raise ValueError(f"{where}: unknown field(s) {unknown}; known: {sorted(known)}")
        if missing:
            raise ValueError(f"{where}: missing field(s) {missing}")
        return cls(**dict(data))


def _mlp(n_in: int, n_hidden: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Linear(n_in, n_hidden), nn.ReLU(), nn.Linear(n_hidden, n_hidden), nn.ReLU()
    )


def gaussian_kl(
    mu_q: torch.Tensor, lv_q: torch.Tensor, mu_p: torch.Tensor, lv_p: torch.Tensor
) -> torch.Tensor:
    """KL(N(mu_q, e^lv_q) || N(mu_p, e^lv_p)) of diagonal Gaussians, summed over the last axis."""
    return 0.5 * (lv_p - lv_q + (lv_q.exp() + (mu_q - mu_p) ** 2) / lv_p.exp() - 1.0).sum(-1)


class VRNN(nn.Module):
    # the standardisation buffers (registered in __init__, typed here for the type checker)
    x_mean: torch.Tensor
    x_std: torch.Tensor
    y_mean: torch.Tensor
    y_std: torch.Tensor

    def __init__(self, config: VRNNConfig = VRNNConfig()) -> None:
        super().__init__()
        self.config = config
        e, c, r, z = config.embed_hidden, config.coder_hidden, config.rnn_hidden, config.z_dim
        self.phi_x = _mlp(config.x_dim, e)
        self.phi_z = _mlp(z, e)
        self.enc = _mlp(e + r, c)
        self.enc_head = nn.Linear(c, 2 * z)
        self.prior = _mlp(r, e)
        self.prior_head = nn.Linear(e, 2 * z)
        self.dec = _mlp(e + r, c)
        self.dec_out = nn.Linear(c, config.y_dim)
        self.rnn = nn.ModuleList(
            nn.GRUCell(2 * e if i == 0 else r, r) for i in range(config.rnn_layers)
        )
        self.register_buffer("x_mean", torch.zeros(config.x_dim))
        self.register_buffer("x_std", torch.ones(config.x_dim))
        self.register_buffer("y_mean", torch.zeros(config.y_dim))
        self.register_buffer("y_std", torch.ones(config.y_dim))

    # -- standardisation -------------------------------------------------------------------

    def set_normalization(self, **stats: np.ndarray) -> None:
        """Set buffers ``x_mean``, ``x_std``, ``y_mean``, ``y_std`` (see
        :func:`.windows.fit_normalization`)."""
        for name, value in stats.items():
            getattr(self, name).copy_(torch.as_tensor(np.asarray(value), dtype=torch.float32))

    # -- building blocks -------------------------------------------------------------------

    def targets(self, x: torch.Tensor) -> torch.Tensor:
        """The decoder's raw targets for features x (B, T, 8): each step's change, minus the
        previous step's change in residual form (0 before the first step)."""
        change = x[..., : self.config.y_dim]
        if not self.config.residual:
            return change
        return change - torch.cat([torch.zeros_like(change[:, :1]), change[:, :-1]], dim=1)

    def zero_state(self, batch: int) -> list[torch.Tensor]:
        return [torch.zeros(batch, self.config.rnn_hidden) for _ in self.rnn]

    def recur(
        self, h: list[torch.Tensor], px: torch.Tensor, pz: torch.Tensor
    ) -> list[torch.Tensor]:
        inp = torch.cat([px, pz], dim=-1)
        out = []
        for cell, h_l in zip(self.rnn, h, strict=True):
            inp = cell(inp, h_l)
            out.append(inp)
        return out

    def posterior(self, px: torch.Tensor, h_top: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self.enc_head(self.enc(torch.cat([px, h_top], dim=-1))).chunk(2, dim=-1)

    def prior_dist(self, h_top: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self.prior_head(self.prior(h_top)).chunk(2, dim=-1)

    def decode(self, pz: torch.Tensor, h_top: torch.Tensor) -> torch.Tensor:
        """Standardised change of the step."""
        return self.dec_out(self.dec(torch.cat([pz, h_top], dim=-1)))

    # -- training --------------------------------------------------------------------------

    def elbo_terms(
        self, x: torch.Tensor, mask: torch.Tensor, noise: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Per-step reconstruction error and KL, (B, T) each, zero where ``mask`` is 0.

        ``x``: raw features (B, T, 8) (the targets come from its first four columns, see
        :meth:`targets`), ``noise``: standard normal (B, T, z) for the reparameterised
        posterior samples."""
        e = self.config.embed_hidden
        # time-major: the recurrence reads one contiguous (B, .) slice per step
        xn = ((x - self.x_mean) / self.x_std).transpose(0, 1)
        yn = ((self.targets(x) - self.y_mean) / self.y_std).transpose(0, 1)
        px = self.phi_x(xn)
        # the parts of the encoder's and the first GRU layer's input products that depend on
        # x only are computed for the whole window at once, outside the recurrence
        enc1, cell1 = layers.linear(self.enc, 0), layers.gru_cells(self.rnn)[0]
        enc_x = nn.functional.linear(px, enc1.weight[:, :e], enc1.bias)
        gru_x = nn.functional.linear(px, cell1.weight_ih[:, :e], layers.gru_biases(cell1)[0])
        win = bptt.run(enc_x, gru_x, noise.transpose(0, 1).contiguous(), bptt.weights(self))
        # prior and decoder depend on no later step: run them on the whole window at once
        mu_p, lv_p = self.prior_dist(win.tops)
        recon = ((self.decode(win.pz, win.tops) - yn) ** 2).sum(-1).t()
        kl = gaussian_kl(win.mu, win.lv, mu_p, lv_p).t()
        recon_mask = mask.clone()
        if self.config.residual:
            recon_mask[:, 0] = 0.0
        return recon * recon_mask, kl * mask

    def rollout_terms(
        self,
        x: torch.Tensor,
        poses: torch.Tensor,
        goal: torch.Tensor,
        obstacles: torch.Tensor,
        mask: torch.Tensor,
        noise: torch.Tensor,
        noise2: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Per-window free-running error (B,), zero for windows with padding (``mask`` (B, T)
        not all 1): encode the first H steps of the raw features ``x`` (B, T, 8) as
        prediction does, roll the T - H later steps out from the prior with ``noise``
        (B, T - H, z), and compare with ``poses`` (B, T + 1, 3), the window's poses at model
        steps, each step's predicted change [dx, dy, d cos, d sin] (in units of the inputs'
        standard deviations) and predicted position (in units of ``ROLLOUT_POSITION_PX``).
        ``goal`` (B, 2) and ``obstacles`` (B, K, 2, inf where a scene has fewer) are the
        windows' scenes. This is the paper's recurrence, in which predictions replace the
        inputs after H steps; the ELBO of :meth:`elbo_terms` teaches one step at a time and
        lets small biases of the predicted change add up over a rollout
        (``docs/experiments.md``).

        Without ``noise2``: the squared error of that rollout, summed over the steps. With
        ``noise2`` (a second draw, shaped as ``noise``): the energy score of the two rollouts
        a, b against the truth t, each the vector of those scaled terms over all steps,
        (|a - t| + |b - t|) / 2 - |a - b| / 2 (Euclidean norms); unlike the squared error it
        does not reward narrowing the samples, and it is lowest, in expectation, when they
        spread as the data do."""
        hist = self.config.history
        h = self.encode_means(x[:, :hist])
        last = poses[:, hist]
        state = torch.cat(
            [last[:, :2], last[:, 2:3].cos(), last[:, 2:3].sin(), x[:, hist - 1, :4]], -1
        )
        truth = torch.cat([poses[..., :2], poses[..., 2:3].cos(), poses[..., 2:3].sin()], -1)
        truth = truth[:, hist:]

        def terms(pred: torch.Tensor) -> torch.Tensor:
            """(B, T - H, 6): the change and position of each predicted step, unscaled."""
            change = torch.diff(torch.cat([truth[:, :1], pred], 1), dim=1)
            return torch.cat([change, pred[..., :2]], -1)

        scale = torch.cat([self.x_std[:4], torch.full((2,), ROLLOUT_POSITION_PX)])

        def gap(u: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
            return (u - v) / scale

        target = terms(truth[:, 1:])
        a = terms(self.free_run(h, state, goal, obstacles, noise))
        full = (mask.min(dim=1).values > 0).to(a.dtype)
        if noise2 is None:  # the changes' and the positions' sums apart, as the preset was trained
            sq = gap(a, target) ** 2
            return (sq[..., :4].sum((1, 2)) + sq[..., 4:].sum((1, 2))) * full
        b = terms(self.free_run(h, state, goal, obstacles, noise2))

        def dist(u: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
            return gap(u, v).flatten(1).norm(dim=1)

        return (0.5 * (dist(a, target) + dist(b, target)) - 0.5 * dist(a, b)) * full

    # -- prediction (reference implementation; see fast.py for the planner's path) ----------

    def encode_means(self, x: torch.Tensor) -> list[torch.Tensor]:
        """GRU state after the observed steps x (B, L, 8 raw), using posterior means
        (differentiable; :meth:`encode` without gradients)."""
        px = self.phi_x((x - self.x_mean) / self.x_std)
        h = self.zero_state(x.shape[0])
        for t in range(x.shape[1]):
            mu, _ = self.posterior(px[:, t], h[-1])
            h = self.recur(h, px[:, t], self.phi_z(mu))
        return h

    @torch.no_grad()
    def encode(self, x: torch.Tensor) -> list[torch.Tensor]:
        """GRU state after the observed steps x (B, L, 8 raw), using posterior means."""
        return self.encode_means(x)

    def free_run(
        self,
        h: list[torch.Tensor],
        state: torch.Tensor,
        goal: torch.Tensor,
        obstacles: torch.Tensor,
        noise: torch.Tensor,
    ) -> torch.Tensor:
        """Differentiable rollout from the prior: ``h`` the encoded state (per layer, (B, r)),
        ``state`` (B, 8) the last pose as [x, y, cos, sin] and the last observed change,
        ``goal`` (2,) or (B, 2), ``obstacles`` (K, 2) or (B, K, 2), ``noise`` (B, N, z)
        standard normal. Returns the integrated [x, y, cos, sin] (B, N, 4); the (cos, sin)
        pair is not normalised."""
        xy, cs, change = state[:, 0:2], state[:, 2:4], state[:, 4:8]
        out = []
        for t in range(noise.shape[1]):
            mu, lv = self.prior_dist(h[-1])
            pz = self.phi_z(mu + (0.5 * lv).exp() * noise[:, t])
            step = self.decode(pz, h[-1]) * self.y_std + self.y_mean
            change = change + step if self.config.residual else step
            xy = xy + change[:, 0:2]
            cs = cs + change[:, 2:4]
            out.append(torch.cat([xy, cs], -1))
            x_t = torch.cat([change, self.ego_vectors(xy, cs, goal, obstacles)], -1)
            h = self.recur(h, self.phi_x((x_t - self.x_mean) / self.x_std), pz)
        return torch.stack(out, 1)

    @staticmethod
    def poses(states: torch.Tensor) -> torch.Tensor:
        """Poses [x, y, theta] (..., 3), theta in [0, 2 pi), of :meth:`free_run`'s states."""
        theta = torch.atan2(states[..., 3:4], states[..., 2:3]).remainder(feat.TWO_PI)
        return torch.cat([states[..., :2], theta], -1)

    @staticmethod
    def ego_vectors(
        xy: torch.Tensor, cs: torch.Tensor, goal: torch.Tensor, obstacles: torch.Tensor
    ) -> torch.Tensor:
        """Torch twin of :func:`features.ego_vectors` for poses given as (x, y) (B, 2) and an
        unnormalised (cos, sin); ``goal`` (2,) or (B, 2), ``obstacles`` (K, 2) or (B, K, 2)
        with inf rows for absent obstacles (no obstacle at all: the vector is 0)."""
        cs = cs / cs.norm(dim=-1, keepdim=True)
        c, s = cs[:, 0], cs[:, 1]
        if obstacles.shape[-2]:
            obs = obstacles.expand(len(xy), *obstacles.shape[-2:])
            d2 = ((xy[:, None, :] - obs) ** 2).sum(-1)
            nearest = obs[torch.arange(len(xy)), d2.argmin(-1)]
            nearest = torch.where(torch.isfinite(nearest), nearest, xy)
        else:
            nearest = xy
        vecs = []
        for d in (goal - xy, nearest - xy):
            vecs += [d[:, 0] * c - d[:, 1] * s, d[:, 0] * s + d[:, 1] * c]
        return torch.stack(vecs, -1) / feat.EGO_SCALE
