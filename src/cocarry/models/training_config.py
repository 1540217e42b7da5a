"""The training configuration: :class:`TrainConfig`, one frozen dataclass whose fields carry
their own help, checked when built; YAML files and the packaged presets load into it.

The defaults are the paper's / the reference's values, except ``recon_weight`` (10, so that
the latent stays in use; the loss and the reason are in :mod:`cocarry.models.training`).
Presets are ``presets/<name>.yaml`` beside this module (``load_config(name)``; ``fast``: the
schedule meant to reach the validation plateau within 10 minutes on 2 cores). A YAML file or
preset lists only the keys it changes; the others keep their defaults.
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

from cocarry.io.userfiles import load_yaml_file
from cocarry.models import features as feat
from cocarry.models.config_fields import check_ints, check_ranges, known_values, opt, yaml_lines
from cocarry.models.vrnn import ROLLOUT_SCORES, VRNNConfig

MODEL_HELP = {
    "x_dim": "input features per step (fixed: 8)",
    "y_dim": "predicted values per step (fixed: 4)",
    "z_dim": "latent size (mean and log-variance heads)",
    "embed_hidden": "units of the feature extractors and the prior (2-layer MLPs)",
    "coder_hidden": "units of the encoder and decoder (2-layer MLPs)",
    "rnn_hidden": "GRU units per layer",
    "rnn_layers": "GRU layers",
    "history": "H: observed model steps before a rollout",
    "length": "T: model steps per training window (T - H are predicted)",
    "frame_skip": "simulator frames per model step",
    "residual": "decoder predicts the change of the change (true) or the change itself (false)",
}


@dataclass(frozen=True)
class TrainConfig:
    """Everything a training run depends on besides the data (see ``--print-config``)."""

    model: VRNNConfig = VRNNConfig()
    stride: int = opt(30, "frames between the starts of consecutive training windows")
    min_steps: int = opt(
        31, "episodes with fewer model steps are dropped (counted); shorter than T are padded"
    )
    val_fraction: float = opt(0.2, "validation share cut from train when the data has no val split")
    recon_weight: float = opt(
        10.0,
        "weight of the squared error against the KL: 1 / (2 sigma^2) of the "
        "Gaussian decoder the ELBO assumes (standardised units)",
    )
    rollout_weight: float = opt(
        0.0,
        "weight of the free-running error (the paper's recurrence: predictions fed back "
        "after H steps) beside the ELBO; 0: the ELBO alone",
    )
    rollout_score: str = opt(
        "squared",
        "how a free run is scored: 'squared', the squared error of one sampled rollout (it "
        "also charges the samples' spread, so it narrows them); 'energy', the energy score "
        "of two (a proper score: the expected error less half the samples' distance, "
        "lowest when the samples spread as the data do)",
    )
    init: str = opt(
        "",
        "start from this checkpoint's weights and standardisation (a file, run directory "
        "or 'default'), of the same model config; '': fresh weights",
    )
    epochs: int = opt(200, "maximum epochs")
    batch_size: int = opt(64, "windows per batch")
    shards: int = opt(
        2,
        "parts of each batch whose gradients are computed in parallel threads, one per "
        "core, and summed (changes results only by float summation order)",
    )
    lr: float = opt(8e-4, "Adam learning rate")
    lr_schedule: str = opt(
        "plateau",
        "'plateau': reduce on validation plateaus (the paper); 'cosine': "
        "decay to lr_floor * lr along a cosine over the whole run, per batch",
    )
    lr_floor: float = opt(0.02, "the cosine schedule's final learning rate, as a fraction of lr")
    plateau_factor: float = opt(0.7, "learning-rate factor when validation loss plateaus")
    plateau_patience: int = opt(5, "epochs without improvement before the learning rate drops")
    early_stop_patience: int = opt(20, "epochs without improvement before training stops")
    min_delta: float = opt(1e-4, "smallest validation-loss decrease that counts as improvement")
    grad_clip: float = opt(1.0, "gradient norm clipping threshold")
    beta_cycles: int = opt(4, "cycles of the linear KL-weight (beta) schedule over the run")
    beta_ramp: float = opt(0.5, "fraction of each cycle over which beta rises from 0 to 1")
    seed: int = opt(0, "seed of weights, batch order and noise")
    val_windows: int = opt(64, "validation windows used for the sampled-futures error")
    val_samples: int = opt(8, "futures sampled per validation window")
    figure_every: int = opt(5, "epochs between sampled-futures figures in TensorBoard (0: never)")
    log_every: int = opt(10, "batches between TensorBoard scalar points")

    def __post_init__(self) -> None:
        positive = (
            "stride",
            "min_steps",
            "epochs",
            "batch_size",
            "shards",
            "plateau_patience",
            "early_stop_patience",
            "beta_cycles",
            "val_windows",
            "val_samples",
            "log_every",
        )
        check_ints(self, positive, 1)
        if self.lr_schedule not in ("plateau", "cosine"):
            raise ValueError(
                f"config 'lr_schedule' must be 'plateau' or 'cosine', got {self.lr_schedule!r}"
            )
        if self.rollout_score not in ROLLOUT_SCORES:
            raise ValueError(
                f"config 'rollout_score' must be one of {ROLLOUT_SCORES}, got "
                f"{self.rollout_score!r}"
            )
        check_ints(self, ("figure_every", "seed"), 0)
        if not isinstance(self.init, str):
            raise ValueError(f"config 'init' must be a checkpoint path or name, got {self.init!r}")
        check_ranges(
            self,
            (
                ("lr", 0, math.inf, False, False),
                ("grad_clip", 0, math.inf, False, False),
                ("recon_weight", 0, math.inf, False, False),
                ("rollout_weight", 0, math.inf, True, False),
                ("plateau_factor", 0, 1, False, False),
                ("beta_ramp", 0, 1, False, True),
                ("lr_floor", 0, 1, False, True),
                ("min_delta", 0, math.inf, True, False),
                ("val_fraction", 0, 1, True, False),
            ),
        )
        if (self.model.x_dim, self.model.y_dim) != (feat.N_FEATURES, feat.N_TARGETS):
            raise ValueError(
                f"config model x_dim/y_dim must be {feat.N_FEATURES}/{feat.N_TARGETS} (the "
                f"features this cocarry computes), got {self.model.x_dim}/{self.model.y_dim}"
            )

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["model"] = self.model.to_dict()
        return d

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], where: str = "config") -> TrainConfig:
        values = known_values(cls, data, where)
        base = VRNNConfig().to_dict()
        model = values.get("model") or {}
        if not isinstance(model, Mapping):
            raise ValueError(f"{where}: 'model' must be a mapping")
        values["model"] = VRNNConfig.from_dict({**base, **model}, where=f"{where}: model")
        try:
            return cls(**values)
        except ValueError as exc:
            raise ValueError(f"{where}: {exc}") from None

    def with_overrides(self, **changes: Any) -> TrainConfig:
        return replace(self, **{k: v for k, v in changes.items() if v is not None})


def config_yaml(config: TrainConfig = TrainConfig()) -> str:
    """The configuration as commented YAML (the defaults document themselves this way)."""
    lines = [
        "# cocarry train configuration; defaults are the paper's / the reference's values.",
        "model:",
    ]
    for name, value in config.model.to_dict().items():
        lines.append(f"  {name}: {value}  # {MODEL_HELP[name]}")
    lines += yaml_lines(config, skip=("model",))
    return "\n".join(lines) + "\n"


PRESETS_DIR = Path(__file__).parent / "presets"


def presets() -> list[str]:
    """Names of the packaged training configurations (``cocarry train --config NAME``)."""
    return sorted(p.stem for p in PRESETS_DIR.glob("*.yaml"))


def load_config(path: str | os.PathLike[str]) -> TrainConfig:
    """A configuration from a YAML file, or a packaged preset by name (see :func:`presets`);
    missing keys keep their defaults."""
    if not Path(path).exists() and str(path) in presets():
        path = PRESETS_DIR / f"{path}.yaml"
    if not Path(path).exists():
        raise ValueError(
            f"{path}: cannot read config (no such file); packaged presets: {', '.join(presets())}"
        )
    data = load_yaml_file(path, "training config (YAML)") or {}
    return TrainConfig.from_dict(data, where=str(path))
