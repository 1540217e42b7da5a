"""The co-policies' training configuration: :class:`PolicyConfig`, one frozen dataclass for
``diffusion``, ``diffusion-h`` and ``bc`` whose fields carry their own help, checked when
built; YAML files and the named presets load into it (``cocarry train --model diffusion
--config fast``).

Defaults (:func:`default_config`): the follow-up paper's optimiser (AdamW, lr 1e-4, weight
decay 1e-6, cosine decay after a linear warm-up), batch 256 and an EMA of the weights, with
a small causal-Transformer denoiser sized for a CPU (the paper's is 8 layers x 256 wide; the
measurement behind the size is in :mod:`cocarry.models.diffusion`). ``bc`` changes only what
an LSTM needs (lr 1e-3, more epochs of its much cheaper steps). The preset ``fast``
(:data:`PRESETS`) is the schedule the shipped checkpoints were trained with, meant to fit 15
minutes on 2 cores: for the diffusion models 12 epochs (about 2,300 batches of the default
dataset) at lr 1e-3, ten times the paper's, for ``bc`` 40 epochs at lr 3e-3. ``mirror`` and
``obs_noise`` (off by default and in ``fast``) are augmentations tried in the closed-loop
self-play check without a clear gain (``docs/experiments.md``). A YAML file or preset lists
only the keys it changes; the others keep the model's defaults.
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

from cocarry.io.userfiles import load_yaml_file
from cocarry.models.config_fields import check_ints, check_ranges, known_values, opt, yaml_lines

MODELS = ("diffusion", "diffusion-h", "bc")


@dataclass(frozen=True)
class PolicyConfig:
    """Everything a co-policy training run depends on besides the data."""

    model: str = opt("diffusion", "which co-policy: diffusion, diffusion-h or bc")
    # the data
    stride: int = opt(
        3,
        "frames between the starts of consecutive training windows (3: one window per "
        "policy step; 1: also the two in-between frame phases)",
    )
    val_fraction: float = opt(0.2, "validation share cut from train when the data has no val split")
    obs_noise: float = opt(
        0.0,
        "std of Gaussian noise added to the normalised training observations (0: none): "
        "closed loop visits states slightly off the demonstrations",
    )
    mirror: bool = opt(
        False,
        "also train on every train episode mirrored top-to-bottom (twice the windows per epoch)",
    )
    # the diffusion denoiser
    d_model: int = opt(64, "diffusion: width of the denoiser's Transformer")
    layers: int = opt(3, "diffusion: Transformer decoder layers (causal over the horizon)")
    heads: int = opt(4, "diffusion: attention heads")
    dropout: float = opt(0.0, "diffusion: dropout inside the Transformer")
    sample_steps: int = opt(8, "diffusion: DDIM denoising steps per plan when not overridden")
    warm_fraction: float = opt(
        0.5, "diffusion: share of the denoising steps run from a warm-started (noised) plan"
    )
    # the behaviour-cloning baseline
    bc_hidden: int = opt(128, "bc: LSTM units")
    bc_components: int = opt(5, "bc: Gaussian-mixture components of the joint action")
    # optimisation
    epochs: int = opt(60, "epochs (the cosine schedule spans all of them)")
    batch_size: int = opt(256, "windows per batch (the paper's)")
    lr: float = opt(1e-4, "AdamW peak learning rate (the paper's)")
    weight_decay: float = opt(1e-6, "AdamW weight decay (the paper's)")
    warmup_steps: int = opt(500, "batches of linear learning-rate warm-up from 0")
    lr_floor: float = opt(0.0, "final learning rate of the cosine decay, as a fraction of lr")
    ema_decay: float = opt(0.995, "decay of the exponential moving average of the weights")
    grad_clip: float = opt(1.0, "gradient norm clipping threshold")
    seed: int = opt(0, "seed of weights, batch order and noise")
    log_every: int = opt(10, "batches between TensorBoard scalar points")

    def __post_init__(self) -> None:
        if self.model not in MODELS:
            raise ValueError(f"config 'model' must be one of {list(MODELS)}, got {self.model!r}")
        check_ints(
            self,
            (
                "stride",
                "d_model",
                "layers",
                "heads",
                "sample_steps",
                "bc_hidden",
                "bc_components",
                "epochs",
                "batch_size",
                "log_every",
            ),
            1,
        )
        check_ints(self, ("warmup_steps", "seed"), 0)
        if self.d_model % self.heads:
            raise ValueError(
                f"config 'd_model' ({self.d_model}) must be a multiple of 'heads' ({self.heads})"
            )
        check_ranges(
            self,
            (
                ("val_fraction", 0, 1, True, False),
                ("dropout", 0, 1, True, False),
                ("obs_noise", 0, math.inf, True, False),
                ("warm_fraction", 0, 1, False, True),
                ("lr", 0, math.inf, False, False),
                ("weight_decay", 0, math.inf, True, False),
                ("lr_floor", 0, 1, True, True),
                ("ema_decay", 0, 1, True, False),
                ("grad_clip", 0, math.inf, False, False),
            ),
        )

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], where: str = "config") -> PolicyConfig:
        """A configuration from a mapping holding every field or some of them; the missing
        ones take the defaults of its ``model`` (:func:`default_config`)."""
        values = known_values(cls, data, where)
        try:
            return default_config(values.pop("model", "diffusion")).with_overrides(**values)
        except ValueError as exc:
            raise ValueError(f"{where}: {exc}") from None

    def with_overrides(self, **changes: Any) -> PolicyConfig:
        return replace(self, **{k: v for k, v in changes.items() if v is not None})


# what each model changes from the dataclass defaults
MODEL_DEFAULTS: dict[str, dict[str, Any]] = {
    "diffusion": {},
    "diffusion-h": {},
    "bc": {"lr": 1e-3, "epochs": 80, "warmup_steps": 100},
}

# named schedules, {name: {model: changes}}; "fast" trained the shipped checkpoints
PRESETS: dict[str, dict[str, dict[str, Any]]] = {
    "fast": {
        "diffusion": {"lr": 1e-3, "epochs": 12, "warmup_steps": 100},
        "diffusion-h": {"lr": 1e-3, "epochs": 12, "warmup_steps": 100},
        "bc": {"lr": 3e-3, "epochs": 40, "warmup_steps": 100},
    }
}


def default_config(model: str = "diffusion") -> PolicyConfig:
    """The documented defaults of ``model`` (module docstring)."""
    if model not in MODELS:
        raise ValueError(f"config 'model' must be one of {list(MODELS)}, got {model!r}")
    return PolicyConfig(model=model, **MODEL_DEFAULTS[model])


def config_yaml(config: PolicyConfig) -> str:
    """The configuration as commented YAML (the defaults document themselves this way)."""
    lines = [f"# cocarry train --model {config.model} configuration"]
    lines += yaml_lines(config)
    return "\n".join(lines) + "\n"


def load_policy_config(path: str | os.PathLike[str], model: str) -> PolicyConfig:
    """The configuration of ``model`` from a YAML file, or a preset of :data:`PRESETS` by name;
    missing keys keep the model's defaults. A file naming another ``model`` is an error."""
    if not Path(path).exists() and str(path) in PRESETS:
        return default_config(model).with_overrides(**PRESETS[str(path)][model])
    if not Path(path).exists():
        raise ValueError(
            f"{path}: cannot read config (no such file); presets: {', '.join(sorted(PRESETS))}"
        )
    data = load_yaml_file(path, "training config (YAML)") or {}
    if not isinstance(data, Mapping):
        raise ValueError(f"{path}: must be a mapping, got {type(data).__name__}")
    if data.get("model", model) != model:
        raise ValueError(f"{path}: 'model' is {data['model']!r} but --model is {model!r}")
    return PolicyConfig.from_dict({**data, "model": model}, where=str(path))
