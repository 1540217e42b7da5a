"""VRNN checkpoints: plain dicts of primitives and tensors, loaded with ``weights_only=True``.

A model checkpoint (``best.pt``, the shipped ``vrnn_default.pt``) is::

    {"format": "cocarry-vrnn", "format_version": 1,
     "config": {VRNNConfig fields}, "state_dict": {name: tensor}, "meta": {json-like}}

A training checkpoint (``last.pt``) holds that dict under ``"model"`` plus the optimiser,
scheduler and RNG states (see :mod:`.training`); :func:`load_model` accepts either, or a run
directory (its ``best.pt``, else ``last.pt``). A checkpoint that does not fit this code -- an
unknown format, a config this version cannot build, parameters whose shapes disagree with
the config -- raises :class:`CheckpointError` naming the file and each mismatch, never a bare
matrix-shape error at the first forward pass.

Architectures: a checkpoint without an ``"architecture"`` key is cocarry's own :class:`VRNN`;
``"architecture": "paper-vrnn"`` holds the paper authors' network (:mod:`.paper`, made by
:mod:`.reference`) with the authors' parameter names (its :class:`VRNNConfig` must pass
:func:`~.paper.config_problems`).

Built-in names: wherever a model is accepted, ``default`` and ``paper`` (:data:`BUILTIN`) name
the checkpoints shipped in the package (a file or directory of that name needs a path such as
``./paper``).
"""

from __future__ import annotations

import io
import os
from collections.abc import Callable, Mapping
from contextlib import ExitStack
from importlib import resources
from pathlib import Path
from typing import Any

import torch

from cocarry.io.atomic import atomic_write
from cocarry.models import features as feat
from cocarry.models.motion import MotionModel
from cocarry.models.paper import ARCHITECTURE as PAPER_ARCHITECTURE
from cocarry.models.paper import PaperMotionModel, PaperVRNN, config_problems
from cocarry.models.vrnn import VRNN, VRNNConfig

FORMAT = "cocarry-vrnn"
FORMAT_VERSION = 1
DEFAULT_NAME = "vrnn_default.pt"
BEST, LAST = "best.pt", "last.pt"
# model name -> packaged file: cocarry's synthetic-data model, and the paper authors' model
# trained on real people (converted from their checkpoint; licence in PAPER_MODEL_LICENSE.txt)
BUILTIN = {"default": DEFAULT_NAME, "paper": "vrnn_paper.pt"}


class CheckpointError(ValueError):
    """A checkpoint that cannot be used; the message names the file and the mismatch."""


def default_checkpoint(name: str = "default") -> resources.abc.Traversable:
    """The checkpoint shipped inside the package under a :data:`BUILTIN` name."""
    return resources.files("cocarry") / "checkpoints" / BUILTIN[name]


def model_payload(net: VRNN, meta: Mapping[str, Any] | None = None) -> dict[str, Any]:
    return {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "config": net.config.to_dict(),
        "state_dict": {k: v.detach().clone() for k, v in net.state_dict().items()},
        "meta": dict(meta or {}),
    }


def save_torch(path: str | os.PathLike[str], obj: Any) -> Path:
    """``torch.save`` through :func:`cocarry.io.atomic.atomic_write` (temp file + rename)."""
    buf = io.BytesIO()
    torch.save(obj, buf)
    return atomic_write(path, lambda fh: fh.write(buf.getvalue()))


def save_model(
    path: str | os.PathLike[str], net: VRNN, meta: Mapping[str, Any] | None = None
) -> Path:
    return save_torch(path, model_payload(net, meta))


def read_checkpoint(path: str | os.PathLike[str]) -> dict[str, Any]:
    """The raw dict of a checkpoint file (CheckpointError naming the file otherwise)."""
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise CheckpointError(f"{path}: no such checkpoint file") from None
    except Exception as exc:  # unpickling errors come in many types
        raise CheckpointError(
            f"{path}: not a loadable checkpoint ({type(exc).__name__}: {exc})"
        ) from None
    if not isinstance(obj, dict):
        raise CheckpointError(f"{path}: not a cocarry checkpoint (holds a {type(obj).__name__})")
    return obj


def read_training_state(path: Path, fmt: str, version: int) -> dict[str, Any]:
    """A training run's ``last.pt`` for ``resume`` (weights-only, :func:`read_checkpoint`):
    ``FileNotFoundError`` when there is none, ``ValueError`` when it is not of format ``fmt``
    at ``version``."""
    if not path.is_file():
        raise FileNotFoundError(f"{path}: nothing to resume (no training checkpoint)")
    saved = read_checkpoint(path)
    if saved.get("format") != fmt or saved.get("format_version") != version:
        raise ValueError(f"{path}: not a {fmt} v{version} training checkpoint")
    return saved


def _model_part(obj: Mapping[str, Any], where: str) -> Mapping[str, Any]:
    if "model" in obj and isinstance(obj["model"], Mapping):  # a training checkpoint
        obj = obj["model"]
    if obj.get("format") != FORMAT:
        raise CheckpointError(f"{where}: not a {FORMAT} checkpoint (format {obj.get('format')!r})")
    version = obj.get("format_version")
    if version != FORMAT_VERSION:
        raise CheckpointError(
            f"{where}: checkpoint format version {version!r}; this cocarry reads {FORMAT_VERSION}"
        )
    for key in ("config", "state_dict"):
        if not isinstance(obj.get(key), Mapping):
            raise CheckpointError(f"{where}: checkpoint has no {key!r} dict")
    return obj


def build_net(
    obj: Mapping[str, Any], where: str = "checkpoint", expect: Mapping[str, Any] | None = None
) -> tuple[VRNN, dict[str, Any]]:
    """The VRNN and meta of a checkpoint dict of cocarry's own architecture, after checking
    that it fits this code (and the config values in ``expect``, e.g. ``{"frame_skip": 1}``)."""
    return _build(obj, where, expect, "vrnn")


def _own_dims(config: VRNNConfig) -> list[str]:
    problems = []
    for name, have in (("x_dim", feat.N_FEATURES), ("y_dim", feat.N_TARGETS)):
        if getattr(config, name) != have:
            problems.append(
                f"config {name}={getattr(config, name)} but this cocarry's model uses {have} "
                f"({'input features' if name == 'x_dim' else 'predicted values'} per step)"
            )
    return problems


# architecture -> (network class, why a config does not fit it, motion-model class)
_ARCHITECTURES: dict[
    str,
    tuple[
        Callable[[VRNNConfig], torch.nn.Module],
        Callable[[VRNNConfig], list[str]],
        Callable[..., MotionModel],
    ],
] = {
    "vrnn": (VRNN, _own_dims, MotionModel),
    PAPER_ARCHITECTURE: (PaperVRNN, config_problems, PaperMotionModel),
}


def _architecture(obj: Mapping[str, Any], where: str) -> str:
    arch = obj.get("architecture", "vrnn")
    if arch not in _ARCHITECTURES:
        raise CheckpointError(
            f"{where}: unknown model architecture {arch!r}; "
            f"this cocarry reads {sorted(_ARCHITECTURES)}"
        )
    return arch


def _build(
    obj: Mapping[str, Any], where: str, expect: Mapping[str, Any] | None, architecture: str
) -> tuple[Any, dict[str, Any]]:
    obj = _model_part(obj, where)
    arch = _architecture(obj, where)
    if arch != architecture:
        raise CheckpointError(f"{where}: holds a {arch!r} model, expected {architecture!r}")
    make, fits, _ = _ARCHITECTURES[arch]
    try:
        config = VRNNConfig.from_dict(obj["config"], where=f"{where}: config")
    except (TypeError, ValueError) as exc:
        raise CheckpointError(f"{where}: incompatible config: {exc}") from None
    problems = fits(config)
    for name, want in (expect or {}).items():
        if getattr(config, name, None) != want:
            problems.append(f"config {name}={getattr(config, name, None)!r}, expected {want!r}")
    if not problems:
        net = make(config)
        problems = _state_problems(net, obj["state_dict"], config.to_dict())
    if problems:
        raise CheckpointError(f"{where}: incompatible checkpoint: " + "; ".join(problems))
    net.load_state_dict(obj["state_dict"])
    return net.eval(), dict(obj.get("meta") or {})


def _state_problems(
    net: torch.nn.Module, state: Mapping[str, Any], config: Mapping[str, Any]
) -> list[str]:
    """Each parameter of ``state`` that is missing, unexpected or misshapen for ``net``."""
    problems = []
    want_shapes = {k: tuple(v.shape) for k, v in net.state_dict().items()}
    for key in sorted(set(want_shapes) - set(state)):
        problems.append(f"parameter {key!r} is missing")
    for key in sorted(set(state) - set(want_shapes)):
        problems.append(f"unexpected parameter {key!r}")
    for key in sorted(set(state) & set(want_shapes)):
        have = tuple(state[key].shape) if isinstance(state[key], torch.Tensor) else None
        if have != want_shapes[key]:
            problems.append(
                f"parameter {key!r} has shape {have}, "
                f"the config {dict(config)} needs {want_shapes[key]}"
            )
    return problems


def build_model(
    obj: Mapping[str, Any],
    where: str = "checkpoint",
    expect: Mapping[str, Any] | None = None,
    threads: int | None = None,
) -> MotionModel:
    """The motion model of a checkpoint dict of any architecture (module docstring)."""
    arch = _architecture(_model_part(obj, where), where)
    net, meta = _build(obj, where, expect, arch)
    return _ARCHITECTURES[arch][2](net, meta, threads)


def resolve(path: str | os.PathLike[str]) -> Path:
    """A checkpoint file, or a run directory's best.pt (else last.pt)."""
    p = Path(path)
    if p.is_dir():
        for name in (BEST, LAST):
            if (p / name).is_file():
                return p / name
        raise CheckpointError(f"{p}: run directory has no {BEST} or {LAST}")
    return p


def _file(path: str | os.PathLike[str] | None, stack: ExitStack) -> tuple[Path, str | None]:
    """The checkpoint file behind ``path`` (a file, run directory or :data:`BUILTIN` name;
    None is ``default``) and the built-in name, if it is one."""
    if path is not None and str(path) not in BUILTIN:
        return resolve(path), None
    name = "default" if path is None else str(path)
    file = stack.enter_context(resources.as_file(default_checkpoint(name)))
    if not Path(file).is_file():
        raise CheckpointError(f"{file}: the {name!r} checkpoint is missing from this installation")
    return Path(file), name


def load_net(
    path: str | os.PathLike[str], expect: Mapping[str, Any] | None = None
) -> tuple[VRNN, dict[str, Any]]:
    """The network (cocarry's own architecture) and meta of ``path``, as :func:`load_model`
    finds it; ``expect``: config values it must have (training from it needs all of them)."""
    with ExitStack() as stack:
        file, _ = _file(path, stack)
        return build_net(read_checkpoint(file), str(file), expect)


def load_model(
    path: str | os.PathLike[str] | None = None,
    *,
    threads: int | None = None,
    expect: Mapping[str, Any] | None = None,
) -> MotionModel:
    """The motion model in ``path`` (file or run directory, or a :data:`BUILTIN` name); None
    loads the default checkpoint shipped with cocarry. ``expect``: config values the caller
    relies on (mismatch -> error)."""
    with ExitStack() as stack:
        file, name = _file(path, stack)
        model = build_model(read_checkpoint(file), str(file), expect, threads)
    model.meta.setdefault("checkpoint", str(file))
    if name:
        model.meta.setdefault("name", name)
    return model
