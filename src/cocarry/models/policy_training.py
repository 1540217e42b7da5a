"""Training the co-policies (``diffusion``, ``diffusion-h``, ``bc``): windows, the loop, its
validation, checkpoints and exact resumption, with the VRNN's habits
(:mod:`cocarry.models.training`). The configuration is
:class:`~cocarry.models.policy_config.PolicyConfig`.

Run directory layout (as the VRNN's)::

    RUN/config.yaml   the full configuration used (written at the start)
    RUN/last.pt       training checkpoint after the latest finished epoch (atomic); its
                      "model" is the EMA weights, so load_policy(RUN/last.pt) works too
    RUN/best.pt       the EMA weights with the best validation loss (atomic)
    RUN/history.json  one record per finished epoch (the training curve)
    RUN/tb/           TensorBoard logs: losses and learning rate

Data (:func:`prepare_policy_data`): the train and val splits (val cut from train with
``val_fraction`` when the dataset has none), each episode cut into one window per start frame
a multiple of ``stride`` apart, with the conventions of :mod:`cocarry.models.copolicy`
(observations, the human's previous forces, the 12 joint actions; edge padding, observation
steps before the start being frame 0's as in :func:`~cocarry.models.copolicy.recent_inputs`). The
normalisation (observation mean and std, floored at :data:`MIN_STD`; action range, at least
:data:`MIN_RANGE` wide) comes from the train windows and is stored in every checkpoint.
With ``mirror`` the train split also holds every train episode reflected top-to-bottom
(:func:`mirror_episode`; the default maps are symmetric that way, so it doubles the
demonstrations of each route); validation stays unmirrored.

Loss: per window, the diffusion noise-prediction error
(:func:`cocarry.models.diffusion.batch_loss`) or the mixture's negative log-likelihood
(:func:`cocarry.models.bc.batch_loss`), averaged over a batch, after Gaussian noise of std
``obs_noise`` (normalised units, from the torch Generator) is added to the batch's
observations. AdamW with a linear warm-up over ``warmup_steps`` batches, then a cosine decay
to ``lr_floor * lr`` at the last batch; gradients clipped to ``grad_clip``. After every batch
the EMA of the weights (:class:`torch.optim.swa_utils.AveragedModel`, decay ``ema_decay``) is
updated. Validation: the same loss of the EMA weights on the val windows with fixed noise
(from ``seed + 1``), every epoch; it decides ``best.pt``.

Determinism: the weights are initialised after ``torch.manual_seed(seed)``, the batch order
comes from a numpy Generator and the diffusion noise from a torch Generator, both seeded from
``seed`` and saved in ``last.pt`` with the weights, the EMA, the optimiser, the scheduler,
torch's global RNG (dropout), the epoch, the global step, best-so-far and the history.
``resume`` restores all of it, so a run killed at any moment and resumed repeats the
unfinished epoch exactly as the uninterrupted run would have (same thread count).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.optim.swa_utils import AveragedModel, get_ema_multi_avg_fn

from cocarry.data.dataset import load_train_val
from cocarry.data.episode import Episode
from cocarry.io.atomic import atomic_write_text
from cocarry.models.checkpoint import BEST, LAST, read_training_state, save_torch
from cocarry.models.config_fields import resumed
from cocarry.models.copolicy import (
    FRAME_STEP,
    HORIZON,
    HUMAN_DIM,
    OBS_STEPS,
    normalize_actions,
    observation_features,
    policy_payload,
    step_actions,
    step_states,
)
from cocarry.models.policy_config import PolicyConfig, config_yaml, default_config
from cocarry.models.training import _batches, _exact_sum
from cocarry.sim.angles import wrap_to_2pi

TRAIN_FORMAT = "cocarry-copolicy-train"
TRAIN_FORMAT_VERSION = 1
MIN_STD = 1e-2  # floor of an observation feature's std (constant features, e.g. padding)
MIN_RANGE = 1e-2  # smallest action range the normalisation divides by


# ----------------------------------------------------------------------------- data


def episode_windows(ep: Episode, stride: int) -> dict[str, np.ndarray]:
    """The training windows of one episode (module docstring): ``obs`` (n, OBS_STEPS, 18),
    ``human`` (n, OBS_STEPS, 2) and ``actions`` (n, HORIZON, 4), float32, one per start frame
    that is a multiple of ``stride`` and begins a complete policy step."""
    scenario = ep.scenario
    obs, human, actions = [], [], []
    past = np.arange(-(OBS_STEPS - 1), 1)
    first = observation_features(ep.states[:1], scenario)
    for phase in range(FRAME_STEP):
        s, a = step_states(ep.states[phase:]), step_actions(ep.actions[phase:])
        n = len(a)
        ks = np.flatnonzero((phase + FRAME_STEP * np.arange(n)) % stride == 0)
        if not len(ks):
            continue
        # row 0: frame 0, the padding of observation steps before the start (as planning's)
        feats = np.concatenate([first, observation_features(s, scenario)])
        j = ks[:, None] + past  # the observation steps, before padding
        obs.append(feats[np.where(j < 0, 0, j + 1)])
        prev = a[np.clip(j - 1, 0, n - 1), 2:4] * (j - 1 >= 0)[..., None]
        human.append(prev)
        steps = np.clip(ks[:, None] + past[0] + np.arange(HORIZON), 0, n - 1)
        actions.append(a[steps])
    if not obs:
        return {
            "obs": np.zeros((0, OBS_STEPS, 18), np.float32),
            "human": np.zeros((0, OBS_STEPS, HUMAN_DIM), np.float32),
            "actions": np.zeros((0, HORIZON, 4), np.float32),
        }
    return {
        "obs": np.concatenate(obs).astype(np.float32),
        "human": np.concatenate(human).astype(np.float32),
        "actions": np.concatenate(actions).astype(np.float32),
    }


_MIRROR_STATE = np.array([1.0, -1.0, -1.0, 1.0, -1.0, -1.0])  # x, y, theta, vx, vy, omega
_MIRROR_ACTION = np.array([1.0, -1.0, 1.0, -1.0])  # both ends' (fx, fy)


def mirror_episode(ep: Episode) -> Episode:
    """``ep`` reflected top-to-bottom in its window (y -> height - y, theta -> -theta, every
    y velocity, spin and y force negated; rewards and the interaction force are invariant):
    the same team behaviour on the mirrored map. Exact for the sim's dynamics; the footprint's
    robot triangle is 1 px off symmetric, so near obstacles it is an approximation."""
    height = float(ep.window[1])

    def states(s: np.ndarray) -> np.ndarray:
        out = s * _MIRROR_STATE
        out[..., 1] += height
        out[..., 2] = wrap_to_2pi(out[..., 2])
        return out

    def points(p: np.ndarray) -> np.ndarray:
        return np.asarray(p) * [1.0, -1.0] + [0.0, height]

    return dataclasses.replace(
        ep,
        states=states(ep.states),
        actions=ep.actions * _MIRROR_ACTION,
        final_state=states(ep.final_state),
        table_init=states(np.append(ep.table_init, [0.0, 0.0, 0.0]))[:3],
        goal=points(ep.goal),
        obstacles=points(ep.obstacles).reshape(-1, 2),
    )


def cut_policy_windows(episodes: list[Episode], stride: int) -> dict[str, np.ndarray]:
    """:func:`episode_windows` of every episode, concatenated in episode order."""
    parts = [episode_windows(ep, stride) for ep in episodes]
    return {key: np.concatenate([p[key] for p in parts]) for key in ("obs", "human", "actions")}


def fit_policy_normalization(windows: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Observation mean and std (floored at :data:`MIN_STD`) and action range (at least
    :data:`MIN_RANGE` wide, centred) of training windows, float32."""
    obs = windows["obs"].reshape(-1, windows["obs"].shape[-1]).astype(np.float64)
    act = windows["actions"].reshape(-1, windows["actions"].shape[-1]).astype(np.float64)
    lo, hi = act.min(0), act.max(0)
    mid, half = (lo + hi) / 2, np.maximum((hi - lo) / 2, MIN_RANGE / 2)
    return {
        "obs_mean": obs.mean(0).astype(np.float32),
        "obs_std": np.maximum(obs.std(0), MIN_STD).astype(np.float32),
        "act_min": (mid - half).astype(np.float32),
        "act_max": (mid + half).astype(np.float32),
    }


def normalized_tensors(
    windows: Mapping[str, np.ndarray], norm: Mapping[str, np.ndarray]
) -> dict[str, torch.Tensor]:
    """Windows as the tensors the losses take: normalised observations and actions, the human
    forces as they are (already in [-1, 1])."""
    return {
        "obs": torch.from_numpy((windows["obs"] - norm["obs_mean"]) / norm["obs_std"]),
        "human": torch.from_numpy(windows["human"]),
        "actions": torch.from_numpy(normalize_actions(windows["actions"], norm).astype(np.float32)),
    }


@dataclass
class PolicyData:
    train: dict[str, torch.Tensor]
    val: dict[str, torch.Tensor]
    normalization: dict[str, np.ndarray]
    info: dict[str, Any]


def prepare_policy_data(data_dir: str | os.PathLike[str], config: PolicyConfig) -> PolicyData:
    """Load the splits, cut them into windows and normalise them (module docstring)."""
    train_eps, val_eps, val_cut = load_train_val(data_dir, config.val_fraction, config.seed)
    if config.mirror:
        train_eps = train_eps + [mirror_episode(ep) for ep in train_eps]
    train, val = (cut_policy_windows(eps, config.stride) for eps in (train_eps, val_eps))
    if not len(train["obs"]) or not len(val["obs"]):
        raise ValueError(f"{data_dir}: no training or validation windows (episodes too short)")
    norm = fit_policy_normalization(train)
    info = {
        "data_dir": str(data_dir),
        "episodes": {"train": len(train_eps), "val": len(val_eps)},
        "val_cut_from_train": val_cut,
        "windows": {"train": len(train["obs"]), "val": len(val["obs"])},
    }
    return PolicyData(normalized_tensors(train, norm), normalized_tensors(val, norm), norm, info)


# ----------------------------------------------------------------------------- the models

# (net, batch, generator) -> per-window loss (B,); net is the model's own module class
BatchLoss = Callable[[Any, Mapping[str, torch.Tensor], torch.Generator], torch.Tensor]


def model_parts(config: PolicyConfig) -> tuple[torch.nn.Module, BatchLoss]:
    """A freshly initialised network of ``config.model`` and its batch loss; for the
    diffusion models the batch holds ``human`` only for ``diffusion-h``."""
    if config.model == "bc":
        from cocarry.models import bc

        return bc.make_net(config), bc.batch_loss
    from cocarry.models import diffusion

    scheduler = diffusion.train_scheduler()
    uses_human = config.model == "diffusion-h"

    def loss(
        net: diffusion.Denoiser, batch: Mapping[str, torch.Tensor], gen: torch.Generator
    ) -> torch.Tensor:
        if not uses_human:
            batch = {k: v for k, v in batch.items() if k != "human"}
        return diffusion.batch_loss(net, scheduler, batch, gen)

    return diffusion.make_net(config), loss


def lr_factor(step: int, warmup: int, total: int, floor: float) -> float:
    """The learning rate at batch ``step`` as a fraction of the peak: linear from 0 over
    ``warmup`` batches, then a cosine from 1 to ``floor`` at batch ``total``."""
    if step < warmup:
        return (step + 1) / warmup
    span = max(1, total - warmup)
    progress = min(1.0, (step - warmup) / span)
    return floor + (1 - floor) * 0.5 * (1 + math.cos(math.pi * progress))


def _subset(data: Mapping[str, torch.Tensor], idx: np.ndarray) -> dict[str, torch.Tensor]:
    t = torch.from_numpy(idx)
    return {k: v[t] for k, v in data.items()}


def validation_loss(
    net: torch.nn.Module,
    loss: BatchLoss,
    data: Mapping[str, torch.Tensor],
    batch_size: int,
    seed: int,
) -> float:
    """Mean per-window loss of ``net`` on ``data``, noise from a generator seeded ``seed``."""
    gen = torch.Generator().manual_seed(seed)
    total, n = 0.0, len(data["obs"])
    net.eval()
    with torch.no_grad():
        for idx in _batches(n, batch_size):
            total += _exact_sum(loss(net, _subset(data, idx), gen))
    return total / n


# ----------------------------------------------------------------------------- the loop


def _resumed_config(
    saved: Mapping[str, Any], state_file: Path, config: PolicyConfig | None, overrides: Mapping
) -> PolicyConfig:
    stored = PolicyConfig.from_dict(saved["train_config"], where=f"{state_file}: train_config")
    return resumed(stored, config, overrides, state_file)


def train_policy(
    data_dir: str | os.PathLike[str],
    run_dir: str | os.PathLike[str],
    config: PolicyConfig | None = None,
    *,
    overrides: Mapping[str, Any] | None = None,
    resume: bool = False,
    progress: bool = True,
    log: Callable[[str], None] = print,
) -> dict[str, Any]:
    """Train (or, with ``resume``, continue training) a co-policy; returns a summary dict.

    The configuration is ``config`` (default: the diffusion defaults) with the non-None
    ``overrides`` applied. Without ``resume`` the run directory must not hold a previous run's
    ``last.pt``. With ``resume`` the run's stored configuration is used; asking for a different
    one is an error naming the differences.
    """
    from torch.utils.tensorboard import SummaryWriter
    from tqdm.auto import tqdm

    run_dir = Path(run_dir)
    state_file = run_dir / LAST
    overrides = dict(overrides or {})
    saved: dict[str, Any] | None = None
    if resume:
        saved = read_training_state(state_file, TRAIN_FORMAT, TRAIN_FORMAT_VERSION)
        config = _resumed_config(saved, state_file, config, overrides)
    elif state_file.exists():
        raise FileExistsError(
            f"{state_file} exists: use --resume to continue that run, or another --out"
        )
    else:
        config = (config or default_config()).with_overrides(**overrides)

    data = prepare_policy_data(data_dir, config)
    torch.manual_seed(config.seed)
    net, loss = model_parts(config)
    ema = AveragedModel(net, multi_avg_fn=get_ema_multi_avg_fn(config.ema_decay), use_buffers=True)
    opt = torch.optim.AdamW(net.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    n_train = len(data.train["obs"])
    total_steps = config.epochs * math.ceil(n_train / config.batch_size)
    warmup, floor = config.warmup_steps, config.lr_floor
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda step: lr_factor(step, warmup, total_steps, floor)
    )
    rng = np.random.default_rng(config.seed)
    gen = torch.Generator().manual_seed(config.seed)
    epoch = step = 0
    best: dict[str, Any] = {"val_loss": math.inf, "epoch": -1}
    history: list[dict[str, Any]] = []
    if saved is not None:
        if saved["data"]["windows"] != data.info["windows"]:
            raise ValueError(
                f"{state_file}: the data changed since the run started (windows "
                f"{saved['data']['windows']} then, {data.info['windows']} now)"
            )
        net.load_state_dict(saved["weights"])
        ema.load_state_dict(saved["ema"])
        opt.load_state_dict(saved["optimizer"])
        sched.load_state_dict(saved["scheduler"])
        rng.bit_generator.state = saved["rng"]["numpy"]
        gen.set_state(saved["rng"]["torch"])
        torch.set_rng_state(saved["rng"]["torch_global"])
        epoch, step = saved["epoch"], saved["global_step"]
        best, history = dict(saved["best"]), list(saved["history"])
        log(f"resuming {run_dir} after epoch {epoch} (step {step})")
    else:
        run_dir.mkdir(parents=True, exist_ok=True)
        atomic_write_text(run_dir / "config.yaml", config_yaml(config))
        log(
            f"training {config.model} on {data.info['windows']['train']} windows "
            f"({data.info['episodes']['train']} episodes), validating on "
            f"{data.info['windows']['val']}"
        )

    writer = SummaryWriter(
        log_dir=str(run_dir / "tb"), purge_step=step if saved is not None else None
    )
    started = time.monotonic()
    wall_before = history[-1]["wall_s"] if history else 0.0
    try:
        while epoch < config.epochs:
            net.train()
            batches: Any = _batches(n_train, config.batch_size, rng.permutation(n_train))
            if progress:
                batches = tqdm(batches, desc=f"epoch {epoch + 1}", leave=False, unit="batch")
            train_sum = 0.0
            for idx in batches:
                batch = _subset(data.train, idx)
                if config.obs_noise > 0:
                    batch["obs"] = batch["obs"] + config.obs_noise * torch.randn(
                        batch["obs"].shape, generator=gen
                    )
                per_window = loss(net, batch, gen)
                opt.zero_grad(set_to_none=True)
                per_window.mean().backward()
                torch.nn.utils.clip_grad_norm_(net.parameters(), config.grad_clip)
                opt.step()
                sched.step()
                ema.update_parameters(net)
                batch_sum = _exact_sum(per_window)
                train_sum += batch_sum
                if step % config.log_every == 0:
                    writer.add_scalar("train/loss", batch_sum / len(idx), step)
                    writer.add_scalar("train/lr", opt.param_groups[0]["lr"], step)
                if progress:
                    batches.set_postfix(loss=f"{batch_sum / len(idx):.4f}")
                step += 1
            val = validation_loss(ema.module, loss, data.val, config.batch_size, config.seed + 1)
            epoch += 1
            improved = val < best["val_loss"]
            if improved:
                best = {"val_loss": val, "epoch": epoch}
            record = {
                "epoch": epoch,
                "step": step,
                "train_loss": train_sum / n_train,
                "val_loss": val,
                "lr": opt.param_groups[0]["lr"],
                "wall_s": wall_before + time.monotonic() - started,
            }
            history.append(record)
            writer.add_scalar("val/loss", val, step)
            writer.flush()
            meta = {"epoch": epoch, "val_loss": val, "data": data.info}
            model = policy_payload(ema.module, config, data.normalization, meta)
            if improved:
                save_torch(run_dir / BEST, model)
            save_torch(
                state_file,
                {
                    "format": TRAIN_FORMAT,
                    "format_version": TRAIN_FORMAT_VERSION,
                    "model": model,
                    "weights": net.state_dict(),
                    "ema": ema.state_dict(),
                    "train_config": config.to_dict(),
                    "optimizer": opt.state_dict(),
                    "scheduler": sched.state_dict(),
                    "rng": {
                        "numpy": rng.bit_generator.state,
                        "torch": gen.get_state(),
                        "torch_global": torch.get_rng_state(),
                    },
                    "epoch": epoch,
                    "global_step": step,
                    "total_steps": total_steps,
                    "best": best,
                    "history": history,
                    "data": data.info,
                },
            )
            atomic_write_text(run_dir / "history.json", json.dumps(history, indent=1) + "\n")
            log(
                f"epoch {epoch:3d}  train {record['train_loss']:.4f}  val {val:.4f}  "
                f"lr {record['lr']:.2e}  {record['wall_s']:.0f}s" + ("  *" if improved else "")
            )
    finally:
        writer.close()
    return {
        "run_dir": str(run_dir),
        "model": config.model,
        "epochs": epoch,
        "best": best,
        "stop_reason": "max_epochs",
        "wall_s": history[-1]["wall_s"] if history else 0.0,
        "data": data.info,
    }
