"""Training the VRNN: the loop, its validation, checkpoints and exact resumption. The
configuration (:class:`~cocarry.models.training_config.TrainConfig`, YAML files, presets) is
:mod:`cocarry.models.training_config`'s.

Run directory layout::

    RUN/config.yaml   the full configuration used (written at the start)
    RUN/last.pt       training checkpoint after the latest finished epoch (atomic)
    RUN/best.pt       model checkpoint with the best validation loss (atomic)
    RUN/history.json  one record per finished epoch (the training curve)
    RUN/tb/           TensorBoard logs: losses, beta, learning rate, and sampled-futures
                      figures when the caller draws them (``train(figure=...)``)

Loss: per real step, ``recon_weight`` times the squared error of the standardised target
plus beta times KL(posterior || prior), averaged over the real steps of a batch. The weight is
the ELBO's 1 / (2 sigma^2) for a Gaussian decoder of noise sigma (in standardised units). With
sigma as large as the targets' own spread (weight 0.5-1), what the history does not predict
about the next change is smaller than the noise the decoder is assumed to have, encoding it in
z never pays for its KL, and the latent collapses (its sampled futures all alike); the
default 10 keeps the latent in use (``docs/experiments.md``). beta follows a cyclic linear
schedule over the whole run (``beta_cycles`` cycles, rising from 0 to 1 over the first
``beta_ramp`` of each, then held at 1), indexed by the global batch counter. The validation
loss is the same with beta = 1 (the negative ELBO, comparable across epochs) on fixed noise;
it drives the learning-rate plateau schedule, early stopping and the choice of ``best.pt``.
``lr_schedule: cosine`` replaces the plateau schedule by a per-batch cosine decay to
``lr_floor * lr``: a run then ends annealed (flat). Short runs that way need a higher
``recon_weight`` than the default to keep the latent in use. The packaged preset ``fast``
(:func:`~cocarry.models.training_config.load_config`, ``presets/fast.yaml``) is that: 56
epochs at lr 4e-3 with ``recon_weight: 40``, meant to reach the default dataset's validation
plateau within 10 minutes on 2 cores. The defaults stay the paper's.

Free-running error. The ELBO teaches the model one step at a time from the true history; in a
rollout its own predictions are its history, and a small bias of the predicted change adds up
over the horizon. With ``rollout_weight`` > 0 each batch also rolls every full window out from
its first H steps as prediction does (:meth:`~cocarry.models.vrnn.VRNN.rollout_terms`: the
paper's recurrence, in which predictions replace the inputs after H steps) and adds that
weight times the error per predicted step, also to the validation loss; autograd
differentiates it, and a step takes about 4.5 times as long (``benchmarks/bench_training.py``).
That error is the squared error of one sampled rollout (``rollout_score: squared``), which
also charges the samples' spread and so narrows it, or the energy score of two
(``rollout_score: energy``), a proper score that does not. ``init`` starts from a checkpoint's
weights and standardisation instead of fresh ones. The preset ``rollout`` fine-tunes a model
with the squared error and the preset ``energy`` with the energy score; the shipped model is
the first and then the second run on the default dataset (what each changed:
``docs/experiments.md``).

Throughput. The recurrence runs in numba kernels with a hand-written backward pass
(:mod:`cocarry.models.bptt`), and each batch in ``shards`` parts on as many threads
(:func:`batch_gradient`); ``benchmarks/bench_training.py`` times a step.

Validation loss and planning. Models of equal validation loss can plan very differently
(``docs/experiments.md``): compare checkpoints by planning with them (``cocarry eval teams``).

Determinism: the weights are initialised after ``torch.manual_seed(seed)``, the batch order
comes from a numpy Generator and the posterior noise from a torch Generator, both seeded from
``seed`` and saved in ``last.pt`` with the model, optimiser, scheduler, epoch, global step
(the beta schedule's position), best-so-far and early-stopping counter. ``resume`` restores
all of it, so a run killed at any moment and resumed repeats the unfinished epoch exactly as
the uninterrupted run would have.
"""

from __future__ import annotations

import json
import math
import os
import time
from collections.abc import Callable, Mapping
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from cocarry.data.dataset import load_train_val
from cocarry.data.episode import Episode
from cocarry.io.atomic import atomic_write_text
from cocarry.models.checkpoint import (
    BEST,
    LAST,
    CheckpointError,
    load_net,
    model_payload,
    read_training_state,
    save_model,
    save_torch,
)
from cocarry.models.config_fields import resumed
from cocarry.models.motion import MotionModel
from cocarry.models.training_config import TrainConfig, config_yaml
from cocarry.models.vrnn import VRNN, VRNNConfig
from cocarry.models.windows import Windows, cut_windows, fit_normalization

TRAIN_FORMAT = "cocarry-vrnn-train"
TRAIN_FORMAT_VERSION = 1


def beta_at(step: int, total_steps: int, cycles: int, ramp: float) -> float:
    """The cyclic linear KL weight at global batch ``step`` of ``total_steps``."""
    cycle = total_steps / cycles
    pos = (step % cycle) / cycle
    return min(1.0, pos / ramp)


# ----------------------------------------------------------------------------- data


@dataclass
class TrainData:
    train: Windows
    val: Windows
    val_episodes: list[Episode]
    info: dict[str, Any]


def prepare_data(data_dir: str | os.PathLike[str], config: TrainConfig) -> TrainData:
    """Load the train and val splits (cutting val from train if the dataset has none) and
    cut both into windows."""
    train_eps, val_eps, val_cut = load_train_val(data_dir, config.val_fraction, config.seed)
    m = config.model
    kw = dict(
        length=m.length, frame_skip=m.frame_skip, stride=config.stride, min_steps=config.min_steps
    )
    train, val = cut_windows(train_eps, **kw), cut_windows(val_eps, **kw)
    if not len(train) or not len(val):
        raise ValueError(
            f"{data_dir}: no training or validation windows (episodes shorter than min_steps="
            f"{config.min_steps} model steps are dropped)"
        )
    info = {
        "data_dir": str(data_dir),
        "episodes": {"train": len(train_eps), "val": len(val_eps)},
        "val_cut_from_train": val_cut,
        "windows": {"train": len(train), "val": len(val)},
        "padded_windows": {"train": train.padded, "val": val.padded},
        "dropped_episodes": {"train": train.dropped, "val": val.dropped},
    }
    return TrainData(train, val, val_eps, info)


# ----------------------------------------------------------------------------- evaluation


def _batches(n: int, size: int, order: np.ndarray | None = None) -> list[np.ndarray]:
    idx = np.arange(n) if order is None else order
    return [idx[i : i + size] for i in range(0, n, size)]


def _exact_sum(values: torch.Tensor) -> float:
    """The correctly rounded sum of a tensor's elements (:func:`math.fsum`): torch's float32
    ``sum`` may add in an order that depends on the data's memory alignment, and the logged
    losses must be the same in every run of a seed (resumption is checked against them)."""
    return math.fsum(values.detach().reshape(-1).tolist())


def validation_loss(
    net: VRNN,
    windows: Windows,
    config: TrainConfig,
    seed: int,
    pool: ThreadPoolExecutor | None = None,
) -> dict[str, float]:
    """The training loss with beta = 1 on fixed noise from ``seed``: the negative ELBO per
    real step plus, when weighted, the free-running error per predicted step; and its parts
    (the reconstruction already weighted, the free-running error not)."""
    gen = torch.Generator().manual_seed(seed)
    rollout = config.rollout_weight > 0

    def sums(b: Batch) -> tuple[float, float, float]:
        with torch.no_grad():  # grad mode is per thread: the pool's threads need it set
            r, k = net.elbo_terms(b.x, b.mask, b.noise)
            err = b.rollout_error(net)
        return _exact_sum(r), _exact_sum(k), 0.0 if err is None else _exact_sum(err)

    recon = kl = steps = free = predicted = 0.0
    for idx in _batches(len(windows), config.batch_size):
        batch = Batch.draw(windows, idx, config, gen)
        shards = batch.shards(config.shards) if pool is not None else [batch]
        for r, k, e in pool.map(sums, shards) if pool is not None else map(sums, shards):
            recon, kl, free = recon + config.recon_weight * r, kl + k, free + e
        steps += float(batch.mask.sum())
        predicted += batch.predicted_steps(config.model)
    rollout_error = free / predicted if rollout and predicted else 0.0
    return {
        "loss": (recon + kl) / steps + config.rollout_weight * rollout_error,
        "recon": recon / steps,
        "kl": kl / steps,
        "rollout": rollout_error,
    }


def window_poses(ep: Episode, start: int, length: int, frame_skip: int) -> np.ndarray:
    """Ground-truth poses of a window (up to length + 1, fewer for a padded window)."""
    return ep.poses[start : start + length * frame_skip + 1 : frame_skip]


def sampled_futures_error(
    model: MotionModel, data: TrainData, config: TrainConfig
) -> dict[str, float]:
    """On the first ``val_windows`` full validation windows (fixed noise): the mean and the
    best-of-n average distance (px) between sampled futures and the truth, and the spread of
    the samples' end points (px, root mean variance)."""
    m = config.model
    rng = np.random.default_rng(config.seed)
    ade, min_ade, spread = [], [], []
    for w in np.flatnonzero(data.val.mask.min(1) > 0)[: config.val_windows]:
        ep = data.val_episodes[data.val.episode[w]]
        poses = window_poses(ep, int(data.val.start[w]), m.length, m.frame_skip)
        futures = model.rollout(
            poses[: m.history + 1], ep.scenario, config.val_samples, m.length - m.history, rng=rng
        )
        err = np.hypot(*(futures[..., :2] - poses[m.history + 1 :, :2]).transpose(2, 0, 1)).mean(1)
        ade.append(err.mean())
        min_ade.append(err.min())
        spread.append(np.sqrt(futures[:, -1, :2].var(0).sum()))
    if not ade:
        return {}
    return {
        "ade_px": float(np.mean(ade)),
        "min_ade_px": float(np.mean(min_ade)),
        "spread_px": float(np.mean(spread)),
    }


# Draws the figure that TensorBoard gets: (episode, histories, futures) -> a matplotlib figure.
FuturesFigure = Callable[[Episode, list[np.ndarray], list[np.ndarray]], Any]


def validation_futures(
    model: MotionModel, data: TrainData, config: TrainConfig
) -> tuple[Episode, list[np.ndarray], list[np.ndarray]]:
    """Sampled futures on the longest validation episode: the episode, the observed poses up
    to each of 4 start times spread over it (history frames + 1, 3), and the
    ``val_samples`` futures sampled from each ((val_samples, T - H, 3), model steps; fixed
    noise from ``seed``)."""
    m = config.model
    ep = max(data.val_episodes, key=lambda e: e.n_steps)
    poses = ep.poses
    span_h, span_f = m.history * m.frame_skip, (m.length - m.history) * m.frame_skip
    starts = np.linspace(span_h, max(span_h, len(poses) - 1 - span_f), 4).astype(int)
    rng = np.random.default_rng(config.seed)
    hists = [poses[t - span_h : t + 1] for t in starts]
    futs = [
        model.rollout(h, ep.scenario, config.val_samples, m.length - m.history, rng=rng)
        for h in hists
    ]
    return ep, hists, futs


# ----------------------------------------------------------------------------- the loop


@dataclass
class Batch:
    """The tensors of one batch of windows (:class:`Windows` rows) and its noise: the
    posterior draws of the ELBO (B, T, z) and, when the free-running error is weighted,
    the prior draws of its rollouts (B, T - H, z)."""

    x: torch.Tensor
    mask: torch.Tensor
    noise: torch.Tensor
    rollout_noise: torch.Tensor | None = None
    rollout_noise2: torch.Tensor | None = None  # the energy score's second draw
    poses: torch.Tensor | None = None
    goal: torch.Tensor | None = None
    obstacles: torch.Tensor | None = None

    @classmethod
    def draw(
        cls,
        windows: Windows,
        idx: np.ndarray,
        train: TrainConfig,
        gen: torch.Generator,
    ) -> Batch:
        """Rows ``idx`` of ``windows`` with fresh noise from ``gen``; the rollouts' draws and
        the windows' poses and scenes only when ``train`` weights the free-running error, and
        a second draw when it scores it with the energy score."""
        config = train.model
        x = torch.from_numpy(windows.x[idx])
        noise = torch.randn((len(idx), x.shape[1], config.z_dim), generator=gen)
        batch = cls(x, torch.from_numpy(windows.mask[idx]), noise)
        if train.rollout_weight > 0:
            steps = config.length - config.history
            batch.rollout_noise = torch.randn((len(idx), steps, config.z_dim), generator=gen)
            if train.rollout_score == "energy":
                batch.rollout_noise2 = torch.randn((len(idx), steps, config.z_dim), generator=gen)
            batch.poses = torch.from_numpy(windows.poses[idx])
            batch.goal = torch.from_numpy(windows.goal[idx])
            batch.obstacles = torch.from_numpy(windows.obstacles[idx])
        return batch

    def shards(self, n: int) -> list[Batch]:
        """The batch cut into up to ``n`` row-slices, in order."""

        def piece(t: torch.Tensor | None, i: int) -> torch.Tensor | None:
            return None if t is None else t.chunk(n)[i]

        return [
            Batch(
                x,
                self.mask.chunk(n)[i],
                self.noise.chunk(n)[i],
                piece(self.rollout_noise, i),
                piece(self.rollout_noise2, i),
                piece(self.poses, i),
                piece(self.goal, i),
                piece(self.obstacles, i),
            )
            for i, x in enumerate(self.x.chunk(n))
        ]

    def rollout_error(self, net: VRNN) -> torch.Tensor | None:
        """``net``'s free-running error per window (B,) on this batch
        (:meth:`~cocarry.models.vrnn.VRNN.rollout_terms`); None when it was not drawn."""
        if self.rollout_noise is None or self.poses is None:
            return None
        if self.goal is None or self.obstacles is None:
            return None
        return net.rollout_terms(
            self.x,
            self.poses,
            self.goal,
            self.obstacles,
            self.mask,
            self.rollout_noise,
            self.rollout_noise2,
        )

    def predicted_steps(self, config: VRNNConfig) -> float:
        """Steps that the free-running error covers: T - H per window without padding."""
        return float((self.mask.min(dim=1).values > 0).sum()) * (config.length - config.history)


def batch_gradient(
    net: VRNN,
    params: list[torch.nn.Parameter],
    batch: Batch,
    config: TrainConfig,
    beta: float,
    pool: ThreadPoolExecutor,
) -> tuple[float, float, float, list[torch.Tensor]]:
    """The batch's summed reconstruction error, KL and free-running error (0 unless
    weighted), and the gradient of its loss with respect to ``params``: ``recon_weight`` *
    recon + ``beta`` * KL per real step, plus ``rollout_weight`` times the free-running
    error per predicted step.

    The batch is cut into ``shards`` parts differentiated in parallel threads, one per core
    (:func:`torch.autograd.grad` per part, so that no gradient accumulates in a racing order;
    the parts' gradients are summed in order). The recurrence's kernels release the GIL, so
    each thread keeps a core busy; torch's own intra-op threads gain far less on these small
    products (``benchmarks/bench_training.py``)."""
    n_real = batch.mask.sum()
    n_pred = max(1.0, batch.predicted_steps(config.model))

    def part(b: Batch) -> tuple[float, float, float, tuple]:
        recon, kl = net.elbo_terms(b.x, b.mask, b.noise)
        loss = (config.recon_weight * recon.sum() + beta * kl.sum()) / n_real
        rollout = 0.0
        err = b.rollout_error(net)
        if err is not None:
            loss = loss + config.rollout_weight * err.sum() / n_pred
            rollout = _exact_sum(err)
        return _exact_sum(recon), _exact_sum(kl), rollout, torch.autograd.grad(loss, params)

    parts = list(pool.map(part, batch.shards(config.shards)))
    grads = [sum(gs[1:], gs[0]) for gs in zip(*(p[3] for p in parts), strict=True)]
    return (
        sum(p[0] for p in parts),
        sum(p[1] for p in parts),
        sum(p[2] for p in parts),
        grads,
    )


def _train_epoch(
    net: VRNN,
    opt: torch.optim.Optimizer,
    windows: Windows,
    config: TrainConfig,
    rng: np.random.Generator,
    gen: torch.Generator,
    step: int,
    total_steps: int,
    writer: Any,
    bar: Callable[..., Any] | None,
    epoch: int,
    pool: ThreadPoolExecutor,
    after_step: Callable[[], Any] | None = None,
) -> tuple[list[float], int, float]:
    """One pass over the windows in the order drawn from ``rng``; returns the epoch's mean
    [loss, recon, kl] per real step (the loss with the free-running error per predicted step
    added) and that error, the new global step and the last beta."""
    net.train()
    params = [p for p in net.parameters() if p.requires_grad]
    batches: Any = _batches(len(windows), config.batch_size, rng.permutation(len(windows)))
    if bar is not None:
        batches = bar(batches, desc=f"epoch {epoch + 1}", leave=False, unit="batch")
    sums = np.zeros(3)
    seen = free = predicted = 0.0
    beta = 0.0
    w = config.rollout_weight
    for idx in batches:
        beta = beta_at(step, total_steps, config.beta_cycles, config.beta_ramp)
        batch = Batch.draw(windows, idx, config, gen)
        r, k, e, grads = batch_gradient(net, params, batch, config, beta, pool)
        for p, g in zip(params, grads, strict=True):
            p.grad = g
        torch.nn.utils.clip_grad_norm_(params, config.grad_clip)
        opt.step()
        if after_step is not None:
            after_step()
        n, n_pred = float(batch.mask.sum()), batch.predicted_steps(config.model)
        r *= config.recon_weight
        sums += (r + beta * k, r, k)
        seen += n
        free, predicted = free + e, predicted + n_pred
        loss = (r + beta * k) / n + (w * e / n_pred if w > 0 and n_pred else 0.0)
        if step % config.log_every == 0:
            scalars = [("loss", loss), ("recon", r / n), ("kl", k / n)]
            if w > 0 and n_pred:
                scalars.append(("rollout", e / n_pred))
            for name, value in scalars + [("beta", beta), ("lr", opt.param_groups[0]["lr"])]:
                writer.add_scalar(f"train/{name}", value, step)
        if bar is not None:
            batches.set_postfix(loss=f"{loss:.3f}", beta=f"{beta:.2f}")
        step += 1
    rollout = free / predicted if w > 0 and predicted else 0.0
    loss, recon, kl = (sums / seen).tolist()
    return [loss + w * rollout, recon, kl, rollout], step, beta


def _state_path(run_dir: Path) -> Path:
    return run_dir / LAST


def _rng_state(rng: np.random.Generator, gen: torch.Generator) -> dict[str, Any]:
    return {"numpy": rng.bit_generator.state, "torch": gen.get_state()}


def train(
    data_dir: str | os.PathLike[str],
    run_dir: str | os.PathLike[str],
    config: TrainConfig | None = None,
    *,
    overrides: Mapping[str, Any] | None = None,
    resume: bool = False,
    progress: bool = True,
    log: Callable[[str], None] = print,
    figure: FuturesFigure | None = None,
) -> dict[str, Any]:
    """Train (or, with ``resume``, continue training) a VRNN; returns a summary dict.

    The configuration is ``config`` (default: the defaults) with the non-None ``overrides``
    applied. Without ``resume`` the run directory must not hold a previous run's ``last.pt``.
    With ``resume`` the run's stored configuration is used; asking for a different one (by
    ``config`` or ``overrides``) is an error naming the differences.

    ``figure`` draws the sampled-futures figure that TensorBoard gets every ``figure_every``
    epochs, from :func:`validation_futures`; None (default) logs none, as this layer draws
    nothing itself (``cocarry train`` passes
    :func:`cocarry.eval.figures.training_futures_figure`).
    """
    from torch.utils.tensorboard import SummaryWriter
    from tqdm.auto import tqdm

    run_dir = Path(run_dir)
    state_file = _state_path(run_dir)
    overrides = dict(overrides or {})
    saved: dict[str, Any] | None = None
    if resume:
        saved = read_training_state(state_file, TRAIN_FORMAT, TRAIN_FORMAT_VERSION)
        stored = TrainConfig.from_dict(saved["train_config"], where=f"{state_file}: train_config")
        config = resumed(stored, config, overrides, state_file)
    elif state_file.exists():
        raise FileExistsError(
            f"{state_file} exists: use --resume to continue that run, or another --out"
        )
    else:
        config = (config or TrainConfig()).with_overrides(**overrides)

    data = prepare_data(data_dir, config)
    torch.manual_seed(config.seed)
    net = VRNN(config.model)
    init: dict[str, Any] = {}  # where the weights came from, for the checkpoints' meta
    if saved is not None:  # the weights come from the run itself (below)
        init = {k: v for k, v in saved["model"].get("meta", {}).items() if k == "init"}
    elif config.init:  # its weights and standardisation: fine-tuning, as from the start
        try:
            start, start_meta = load_net(config.init, config.model.to_dict())
        except CheckpointError as exc:
            raise CheckpointError(f"config 'init': {exc}") from None
        net.load_state_dict(start.state_dict())
        init = {"init": {"checkpoint": config.init, "meta": start_meta}}
    else:
        net.set_normalization(**fit_normalization(data.train, config.model.residual))
    opt = torch.optim.Adam(net.parameters(), lr=config.lr)
    n_batches = math.ceil(len(data.train) / config.batch_size)
    total_steps = config.epochs * n_batches
    cosine = config.lr_schedule == "cosine"  # stepped per batch; "plateau" per epoch on val loss
    sched: Any  # the two schedulers' step() signatures differ
    if cosine:
        sched = torch.optim.lr_scheduler.CosineAnnealingLR(
            opt, T_max=total_steps, eta_min=config.lr * config.lr_floor
        )
    else:
        sched = torch.optim.lr_scheduler.ReduceLROnPlateau(
            opt, factor=config.plateau_factor, patience=config.plateau_patience
        )
    rng = np.random.default_rng(config.seed)
    gen = torch.Generator().manual_seed(config.seed)
    epoch = step = bad_epochs = 0
    best = {"val_loss": math.inf, "epoch": -1}
    history: list[dict[str, Any]] = []
    if saved is not None:
        if saved["data"]["windows"] != data.info["windows"]:
            raise ValueError(
                f"{state_file}: the data changed since the run started (windows "
                f"{saved['data']['windows']} then, {data.info['windows']} now)"
            )
        net.load_state_dict(saved["model"]["state_dict"])
        opt.load_state_dict(saved["optimizer"])
        sched.load_state_dict(saved["scheduler"])
        rng.bit_generator.state = saved["rng"]["numpy"]
        gen.set_state(saved["rng"]["torch"])
        epoch, step, bad_epochs = saved["epoch"], saved["global_step"], saved["bad_epochs"]
        best, history = dict(saved["best"]), list(saved["history"])
        log(f"resuming {run_dir} after epoch {epoch} (step {step})")
    else:
        run_dir.mkdir(parents=True, exist_ok=True)
        atomic_write_text(run_dir / "config.yaml", config_yaml(config))
        windows, episodes = data.info["windows"], data.info["episodes"]
        log(
            f"training on {windows['train']} windows ({episodes['train']} episodes), "
            f"validating on {windows['val']}; {data.info['dropped_episodes']['train']} train "
            f"episodes dropped as too short, {data.info['padded_windows']['train']} windows padded"
        )

    writer = SummaryWriter(
        log_dir=str(run_dir / "tb"), purge_step=step if saved is not None else None
    )
    pool = ThreadPoolExecutor(config.shards, thread_name_prefix="cocarry-train")
    started = time.monotonic()
    wall_before = history[-1]["wall_s"] if history else 0.0
    stop_reason = "max_epochs"
    try:
        while epoch < config.epochs:
            if bad_epochs >= config.early_stop_patience:
                stop_reason = "early_stop"
                break
            sums, step, beta = _train_epoch(
                net,
                opt,
                data.train,
                config,
                rng,
                gen,
                step,
                total_steps,
                writer,
                tqdm if progress else None,
                epoch,
                pool,
                sched.step if cosine else None,
            )
            net.eval()
            val = validation_loss(net, data.val, config, config.seed + 1, pool)
            model = MotionModel(net)
            futures = sampled_futures_error(model, data, config)
            if not cosine:
                sched.step(val["loss"])
            epoch += 1
            improved = val["loss"] < best["val_loss"] - config.min_delta
            if improved:
                best, bad_epochs = {"val_loss": val["loss"], "epoch": epoch}, 0
            else:
                bad_epochs += 1
            record = {
                "epoch": epoch,
                "step": step,
                "train_loss": sums[0],
                "train_recon": sums[1],
                "train_kl": sums[2],
                "val_loss": val["loss"],
                "val_recon": val["recon"],
                "val_kl": val["kl"],
                **(
                    {"train_rollout": sums[3], "val_rollout": val["rollout"]}
                    if config.rollout_weight > 0
                    else {}
                ),
                **{f"val_{k}": v for k, v in futures.items()},
                "beta": beta,
                "lr": opt.param_groups[0]["lr"],
                "wall_s": wall_before + time.monotonic() - started,
            }
            history.append(record)
            for key in ("loss", "recon", "kl"):
                writer.add_scalar(f"val/{key}", val[key], step)
            for key, value in futures.items():
                writer.add_scalar(f"val/{key}", value, step)
            if figure is not None and config.figure_every and epoch % config.figure_every == 0:
                drawn = figure(*validation_futures(model, data, config))
                writer.add_figure("val/sampled_futures", drawn, step)
            writer.flush()
            meta = {
                "epoch": epoch,
                "val_loss": val["loss"],
                "data": data.info,
                "train_config": config.to_dict(),
                **init,
            }
            if improved:
                save_model(run_dir / BEST, net, meta)
            save_torch(
                state_file,
                {
                    "format": TRAIN_FORMAT,
                    "format_version": TRAIN_FORMAT_VERSION,
                    "model": model_payload(net, meta),
                    "train_config": config.to_dict(),
                    "optimizer": opt.state_dict(),
                    "scheduler": sched.state_dict(),
                    "rng": _rng_state(rng, gen),
                    "epoch": epoch,
                    "global_step": step,
                    "total_steps": total_steps,
                    "best": best,
                    "bad_epochs": bad_epochs,
                    "history": history,
                    "data": data.info,
                },
            )
            atomic_write_text(run_dir / "history.json", json.dumps(history, indent=1) + "\n")
            log(
                f"epoch {epoch:3d}  train {record['train_loss']:.4f}  val {val['loss']:.4f} "
                f"(recon {val['recon']:.4f} kl {val['kl']:.4f})  "
                + (
                    f"ade {futures['ade_px']:.1f}px min {futures['min_ade_px']:.1f}px spread "
                    f"{futures['spread_px']:.1f}px  "
                    if futures
                    else ""
                )
                + f"beta {beta:.2f} lr {record['lr']:.2e}  {record['wall_s']:.0f}s"
                + ("  *" if improved else "")
            )
    finally:
        writer.close()
        pool.shutdown()
    return {
        "run_dir": str(run_dir),
        "epochs": epoch,
        "best": best,
        "stop_reason": stop_reason,
        "wall_s": history[-1]["wall_s"] if history else 0.0,
        "data": data.info,
    }
