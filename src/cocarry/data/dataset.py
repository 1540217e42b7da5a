"""A dataset: a directory of episode files in fixed splits, plus a ``dataset.json`` manifest.

Layout::

    <root>/dataset.json          seed, build config, cocarry version, counts per split
    <root>/train/*.npz           training demonstrations (training maps)
    <root>/val/*.npz             validation (the paper's 80:20 split of the same pool)
    <root>/test_holdout/*.npz    held-out demonstrations on training maps
    <root>/unseen_map/*.npz      demonstrations on the unseen maps

Hidden files (the atomic writer's temp files start with ".") are never episodes.
"""

from __future__ import annotations

import json
import logging
import os
from collections import Counter, defaultdict
from collections.abc import Callable, Iterable, Mapping, Sequence
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, TypeVar

import numpy as np

from cocarry import __version__
from cocarry.data.episode import Episode, EpisodeError, load_episode
from cocarry.data.recorder import save_numbered
from cocarry.io.atomic import atomic_write_text

log = logging.getLogger(__name__)

SPLITS = ("train", "val", "test_holdout", "unseen_map")
MANIFEST = "dataset.json"
MANIFEST_FORMAT = "cocarry-dataset"
MANIFEST_VERSION = 1
IDLE_THRESHOLD = 0.05  # an agent whose action vector is shorter than this is idle

_Item = TypeVar("_Item")


def _check_split(split: str) -> str:
    if split not in SPLITS:
        raise ValueError(f"unknown split {split!r}; expected one of {SPLITS}")
    return split


def split_dir(root: str | os.PathLike[str], split: str) -> Path:
    return Path(root) / _check_split(split)


def create_dataset_dir(root: str | os.PathLike[str]) -> Path:
    """Make ``root`` and its split directories (existing content is kept)."""
    root = Path(root)
    for split in SPLITS:
        (root / split).mkdir(parents=True, exist_ok=True)
    return root


def npz_files(folder: Path) -> list[Path]:
    """The episode files (``*.npz``, not hidden) directly in ``folder``, sorted by name."""
    return sorted(p for p in folder.glob("*.npz") if not p.name.startswith(".") and p.is_file())


def episode_files(root: str | os.PathLike[str], split: str) -> list[Path]:
    """The split's episode files, sorted by name (an absent split is empty)."""
    d = split_dir(root, split)
    return npz_files(d) if d.is_dir() else []


def add_episode(root: str | os.PathLike[str], split: str, ep: Episode, prefix: str = "ep") -> Path:
    """Save ``ep`` into ``split`` under the next free sortable name (see :mod:`.recorder`)."""
    return save_numbered(ep, split_dir(root, split), prefix)


def split_counts(root: str | os.PathLike[str]) -> dict[str, int]:
    return {split: len(episode_files(root, split)) for split in SPLITS}


def write_manifest(
    root: str | os.PathLike[str],
    *,
    seed: int | None,
    config: Mapping[str, Any] | None = None,
    **fields: Any,
) -> Path:
    """Write ``dataset.json`` atomically: seed, build config, version, creation time and the
    current file counts per split; ``fields`` adds further JSON entries."""
    manifest = {
        "format": MANIFEST_FORMAT,
        "format_version": MANIFEST_VERSION,
        "seed": seed,
        "config": dict(config or {}),
        "cocarry_version": __version__,
        "created": datetime.now(UTC).isoformat(timespec="seconds"),
        "counts": split_counts(root),
        **fields,
    }
    text = json.dumps(manifest, indent=2, sort_keys=True, allow_nan=False) + "\n"
    return atomic_write_text(Path(root) / MANIFEST, text)


def read_manifest(root: str | os.PathLike[str]) -> dict[str, Any]:
    """The manifest as a dict; ValueError naming the file if it is missing or malformed."""
    path = Path(root) / MANIFEST
    try:
        manifest = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ValueError(f"{path}: no dataset manifest (is {root} a cocarry dataset?)") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(f"{path}: unreadable dataset manifest ({exc})") from None
    if not isinstance(manifest, dict) or manifest.get("format") != MANIFEST_FORMAT:
        raise ValueError(f"{path}: not a {MANIFEST_FORMAT} manifest")
    return manifest


def load_split(
    root: str | os.PathLike[str],
    split: str,
    skip_bad: bool = False,
    bad: list[EpisodeError] | None = None,
) -> list[Episode]:
    """Load every episode of ``split`` in file-name order (:func:`load_files`)."""
    return load_files(episode_files(root, split), skip_bad, bad)


def load_files(
    files: Iterable[Path], skip_bad: bool = False, bad: list[EpisodeError] | None = None
) -> list[Episode]:
    """Load the episode ``files`` in their order.

    With ``skip_bad=False`` the first bad file raises its :class:`EpisodeError` (which names
    it). With ``skip_bad=True`` each bad file is logged as a warning and appended to ``bad``
    (if given; ``err.path`` is the file), and the rest are returned.
    """
    episodes = []
    for path in files:
        try:
            episodes.append(load_episode(path))
        except EpisodeError as exc:
            if not skip_bad:
                raise
            log.warning("skipping bad episode file: %s", exc)
            if bad is not None:
                bad.append(exc)
    return episodes


def train_val_split(
    items: Sequence[_Item], val_fraction: float, seed: int
) -> tuple[list[_Item], list[_Item]]:
    """Shuffle ``items`` with ``seed`` and cut off ``round(val_fraction * n)`` for validation
    (the paper uses 80:20)."""
    if not 0.0 <= val_fraction <= 1.0:
        raise ValueError(f"val_fraction must be in [0, 1], got {val_fraction}")
    order = np.random.default_rng(seed).permutation(len(items))
    n_val = int(round(val_fraction * len(items)))
    return [items[i] for i in order[n_val:]], [items[i] for i in order[:n_val]]


def load_train_val(
    data_dir: str | os.PathLike[str], val_fraction: float, seed: int
) -> tuple[list[Episode], list[Episode], bool]:
    """A training run's episodes: the ``train`` and ``val`` splits of ``data_dir``, with val
    cut from train (:func:`train_val_split`) when the dataset has none; the third value says
    whether it was. ``ValueError`` naming the directory when train is empty or too small to
    cut a val split from."""
    train_eps = load_split(data_dir, "train")
    val_eps = load_split(data_dir, "val")
    if not train_eps:
        raise ValueError(f"{data_dir}: the train split has no episodes")
    val_cut = not val_eps
    if val_cut:
        train_eps, val_eps = train_val_split(train_eps, val_fraction, seed)
        if not val_eps:
            raise ValueError(f"{data_dir}: no val split and too few train episodes to cut one")
    return train_eps, val_eps, val_cut


# ------------------------------------------------------------------------------ summaries


def _stats(values: Iterable[float]) -> dict[str, float] | None:
    arr = np.fromiter(values, dtype=np.float64)
    if arr.size == 0:
        return None
    return {
        "mean": float(arr.mean()),
        "std": float(arr.std()),
        "min": float(arr.min()),
        "max": float(arr.max()),
    }


def fluency_flags(actions: np.ndarray, threshold: float = IDLE_THRESHOLD) -> dict[str, np.ndarray]:
    """Per-step flags from (T, 4) actions: robot idle, human idle, both idle (functional
    delay) and both acting (concurrent activity); an agent is idle when ``|a| < threshold``."""
    robot_idle = np.hypot(actions[:, 0], actions[:, 1]) < threshold
    human_idle = np.hypot(actions[:, 2], actions[:, 3]) < threshold
    return {
        "robot_idle": robot_idle,
        "human_idle": human_idle,
        "functional_delay": robot_idle & human_idle,
        "concurrent": ~robot_idle & ~human_idle,
    }


def summarize(
    episodes: Sequence[Episode],
    route_classifier: Callable[[Episode], str] | None = None,
) -> dict[str, Any]:
    """Summary statistics of a list of episodes (see :func:`dataset_info`)."""
    n = len(episodes)
    steps = sum(ep.n_steps for ep in episodes)
    speeds = (
        np.concatenate([np.hypot(ep.states[:, 3], ep.states[:, 4]) for ep in episodes])
        if n
        else np.zeros(0)
    )
    forces = np.concatenate([ep.interaction_force for ep in episodes]) if n else np.zeros(0)
    flags: dict[str, float] = {}
    if n:
        per_ep = [fluency_flags(ep.actions) for ep in episodes]
        flags = {k: float(sum(f[k].sum() for f in per_ep) / steps) for k in per_ep[0]}
    per_map: dict[str, int] = dict(sorted(Counter(ep.scenario_name for ep in episodes).items()))
    info: dict[str, Any] = {
        "episodes": n,
        "steps": steps,
        "sources": dict(sorted(Counter(ep.source for ep in episodes).items())),
        "outcomes": dict(sorted(Counter(ep.outcome for ep in episodes).items())),
        "success_rate": (sum(ep.success for ep in episodes) / n) if n else None,
        "duration_s": _stats(ep.duration for ep in episodes),
        "success_duration_s": _stats(ep.duration for ep in episodes if ep.success),
        "per_map_set": dict(sorted(Counter(ep.map_set for ep in episodes).items())),
        "per_map": per_map,
        "mean_speed_px_s": float(speeds.mean()) if speeds.size else None,
        "interaction_force": _stats(forces),
        "mean_abs_interaction_force": float(np.abs(forces).mean()) if forces.size else None,
        "idle_fraction": flags,
        "route_classes": None,
    }
    if route_classifier is not None:
        routes: dict[str, Counter[str]] = defaultdict(Counter)
        for ep in episodes:
            routes[ep.scenario_name][route_classifier(ep)] += 1
        info["route_classes"] = {
            name: dict(sorted(c.items())) for name, c in sorted(routes.items())
        }
    return info


def dataset_info(
    root: str | os.PathLike[str],
    route_classifier: Callable[[Episode], str] | None = None,
) -> dict[str, Any]:
    """Summary of a dataset directory, reading every split and skipping (and listing) bad
    files instead of failing.

    Keys: ``root``, ``manifest`` (None if absent or unreadable), ``manifest_error`` (why a
    ``dataset.json`` that is there cannot be read, else None), ``counts`` (loadable episodes
    per split), ``bad_files`` (list of {path, error}), the summary of all episodes
    (``episodes``, ``steps``, ``sources``, ``outcomes``, ``success_rate``, ``duration_s`` and
    ``success_duration_s`` as mean/std/min/max seconds, ``per_map_set``, ``per_map`` (by
    scenario name), ``mean_speed_px_s``, ``interaction_force`` stats,
    ``mean_abs_interaction_force``, ``idle_fraction`` (robot_idle, human_idle,
    functional_delay, concurrent: fraction of steps, an agent idle when ``|a| < 0.05``),
    ``route_classes``) and ``per_split`` with the same summary for each split.

    ``route_classes`` is ``{scenario name: {route class: count}}`` computed with
    ``route_classifier(episode) -> str`` when one is given, else None.
    """
    root = Path(root)
    manifest: dict[str, Any] | None = None
    manifest_error: str | None = None
    if (root / MANIFEST).exists():
        try:
            manifest = read_manifest(root)
        except ValueError as exc:
            manifest_error = str(exc)
    bad: list[EpisodeError] = []
    by_split = {split: load_split(root, split, skip_bad=True, bad=bad) for split in SPLITS}
    everything = [ep for eps in by_split.values() for ep in eps]
    return {
        "root": str(root),
        "manifest": manifest,
        "manifest_error": manifest_error,
        "counts": {split: len(eps) for split, eps in by_split.items()},
        "bad_files": [{"path": str(e.path), "error": str(e)} for e in bad],
        **summarize(everything, route_classifier),
        "per_split": {split: summarize(eps, route_classifier) for split, eps in by_split.items()},
    }
