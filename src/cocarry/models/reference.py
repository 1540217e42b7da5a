"""Import the paper authors' VRNN checkpoint (a PyTorch Lightning file) into cocarry's format.

``cocarry model import-reference CKPT --out FILE`` runs :func:`import_reference`. Loading runs
no code: ``torch.load(weights_only=True)`` with one class allowed beyond plain data,
``argparse.Namespace`` (how Lightning stores the hyper-parameters); a checkpoint that needs any
other global is refused before it is unpickled, naming the globals. The hyper-parameters that
fix the architecture must be the published model's (:data:`ARCHITECTURE_HPARAMS`), and the
weights must be exactly :class:`~.paper.PaperVRNN`'s names and shapes; each mismatch is named
in one :class:`~.checkpoint.CheckpointError`.

The result is a cocarry checkpoint (:mod:`.checkpoint`) with ``"architecture": "paper-vrnn"``,
the authors' ``state_dict`` unchanged, and in ``meta`` the source's sha256, epoch, step, best
validation loss, all its hyper-parameters and the attribution (:data:`ATTRIBUTION`).
"""

from __future__ import annotations

import argparse
import hashlib
import os
from pathlib import Path
from typing import Any

import torch

from cocarry.models.checkpoint import (
    FORMAT,
    FORMAT_VERSION,
    CheckpointError,
    build_model,
    save_torch,
)
from cocarry.models.paper import ARCHITECTURE, PAPER_CONFIG

# The authors' hyper-parameter -> (the value of the published model, what it fixes). The window
# geometry counts frames there (H = 30 frames = 6 steps of skip 5).
ARCHITECTURE_HPARAMS: dict[str, tuple[Any, str]] = {
    "LSIZE": (8, "features per step"),
    "NLAT": (6, "latent size"),
    "RSIZE": (64, "hidden units"),
    "n_layers": (2, "GRU layers"),
    "H": (30, "history frames"),
    "SEQ_LEN": (120, "window frames"),
    "skip": (5, "frames per model step"),
    "include_actions": (False, "actions as inputs"),
}
ALLOWED_GLOBALS = ("argparse.Namespace",)
ATTRIBUTION = (
    "VRNN weights trained on real human-human demonstrations by the authors of 'It Takes Two: "
    "Learning to Plan for Human-Robot Cooperative Carrying' (Ng et al., 2023; code MIT License, "
    "copyright 2023 Eley Ng), published in the repository of Yang and Mavrogiannis, 'Implicit "
    "Communication in Human-Robot Collaborative Transport' (2025; "
    "github.com/fluentrobotics/icmpc_collab_transport, BSD-3-Clause, copyright (c) 2025 "
    "Fluent Robotics Lab)."
)


def read_lightning(path: str | os.PathLike[str]) -> dict[str, Any]:
    """The dict in a Lightning checkpoint, loaded without running code (module docstring)."""
    try:
        needed = torch.serialization.get_unsafe_globals_in_checkpoint(path)
    except FileNotFoundError:
        raise CheckpointError(f"{path}: no such checkpoint file") from None
    except Exception as exc:  # not a zip checkpoint, truncated ...
        raise CheckpointError(
            f"{path}: not a readable PyTorch checkpoint ({type(exc).__name__}: {exc})"
        ) from None
    refused = sorted(set(needed) - set(ALLOWED_GLOBALS))
    if refused:
        raise CheckpointError(
            f"{path}: refused: loading would need the global(s) {', '.join(refused)}; "
            f"only {', '.join(ALLOWED_GLOBALS)} is allowed"
        )
    try:
        with torch.serialization.safe_globals([argparse.Namespace]):
            obj = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
        raise CheckpointError(
            f"{path}: not a loadable checkpoint ({type(exc).__name__}: {first})"
        ) from None
    if not isinstance(obj, dict) or not isinstance(obj.get("state_dict"), dict):
        raise CheckpointError(f"{path}: not a Lightning checkpoint (no 'state_dict' dict)")
    return obj


def _hparams(obj: dict[str, Any], where: str) -> dict[str, Any]:
    hp = obj.get("hyper_parameters")
    if isinstance(hp, dict) and "hparams" in hp:
        hp = hp["hparams"]
    if isinstance(hp, argparse.Namespace):
        hp = vars(hp)
    if not isinstance(hp, dict):
        raise CheckpointError(f"{where}: the checkpoint has no hyper-parameters")
    return dict(hp)


def _json_value(value: Any) -> Any:
    return value if isinstance(value, (str, int, float, bool, type(None))) else repr(value)


def convert(path: str | os.PathLike[str]) -> dict[str, Any]:
    """The cocarry checkpoint dict of the authors' checkpoint at ``path`` (checked: it builds)."""
    where = str(path)
    obj = read_lightning(path)
    hp = _hparams(obj, where)
    problems = []
    for name, (want, meaning) in ARCHITECTURE_HPARAMS.items():
        if name not in hp:
            problems.append(f"hyper-parameter {name!r} ({meaning}) is missing")
        elif hp[name] != want:
            problems.append(
                f"hyper-parameter {name}={hp[name]!r} ({meaning}), the paper's model has {want!r}"
            )
    if problems:
        raise CheckpointError(f"{where}: not the paper's architecture: " + "; ".join(problems))
    config = PAPER_CONFIG  # what the checked hyper-parameters describe
    state = {
        k: v.detach().to(torch.float32).contiguous().clone() if isinstance(v, torch.Tensor) else v
        for k, v in obj["state_dict"].items()
    }
    digest = hashlib.sha256(Path(path).read_bytes()).hexdigest()
    best = [
        cb.get("best_model_score")
        for cb in (obj.get("callbacks") or {}).values()
        if isinstance(cb, dict)
    ]
    meta = {
        "source": "the paper authors' published VRNN checkpoint (real human-human demonstrations)",
        "source_file": Path(path).name,
        "source_sha256": digest,
        "epoch": obj.get("epoch"),
        "global_step": obj.get("global_step"),
        "lightning_version": obj.get("pytorch-lightning_version"),
        "best_val_loss": float(best[0]) if best and isinstance(best[0], torch.Tensor) else None,
        "hyper_parameters": {k: _json_value(v) for k, v in hp.items()},
        "attribution": ATTRIBUTION,
    }
    payload = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "architecture": ARCHITECTURE,
        "config": config.to_dict(),
        "state_dict": state,
        "meta": meta,
    }
    build_model(payload, where)  # names every missing, unexpected or misshapen parameter
    return payload


def import_reference(path: str | os.PathLike[str], out: str | os.PathLike[str]) -> Path:
    """Convert the authors' checkpoint at ``path`` and write it to ``out`` (atomically)."""
    return save_torch(out, convert(path))
