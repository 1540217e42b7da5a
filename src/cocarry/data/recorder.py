"""Write each episode, complete, as soon as it ends: recorded here step by step, or built by
the episode loop (:meth:`EpisodeRecorder.write`).

Files are named ``<prefix>-<index:06d>-<scenario>.npz``: sortable by index, which continues
after the highest index already in the directory (so a restarted recorder appends). Each file
is written atomically and never overwrites another (a hard link puts it in place; if a
concurrent writer took the name first, the next index is tried), so killing the process at any
moment leaves only complete episode files and loses none that were finished.
"""

from __future__ import annotations

import os
import re
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from cocarry.data.episode import Episode, save_episode
from cocarry.io.atomic import remove_stale_temp_files
from cocarry.sim.scenario import Scenario

META_KEYS = frozenset({"source", "participants", "seed", "extra"})


def checked_meta(meta: Mapping[str, Any] | None) -> dict[str, Any]:
    """A copy of an episode's ``meta`` (``source``, ``participants``, ``seed``, ``extra``; see
    :class:`~cocarry.data.episode.Episode`); any other key is a ``ValueError``."""
    meta = dict(meta or {})
    unknown = sorted(set(meta) - META_KEYS)
    if unknown:
        raise ValueError(f"unknown episode meta key(s) {unknown}; allowed: {sorted(META_KEYS)}")
    return meta


def common_plans(plans: Sequence[np.ndarray | None]) -> list[np.ndarray | None] | None:
    """An episode's per-step plans ready to store: None when no step had one, else each plan
    cut to the shortest horizon among them (a real-time planner shortens its horizon when it
    runs late), so every stored pose is one that was planned."""
    if all(p is None for p in plans):
        return None
    h = min(len(p) for p in plans if p is not None)
    return [None if p is None else p[:h] for p in plans]


def scenario_slug(name: str) -> str:
    """A file-name-safe form of a scenario name ("train/start0-obs1" -> "train-start0-obs1")."""
    return re.sub(r"[^A-Za-z0-9_]+", "-", name).strip("-") or "episode"


def next_index(directory: Path, prefix: str) -> int:
    """One more than the highest ``<prefix>-<index>-`` in ``directory`` (0 if none)."""
    if not directory.is_dir():
        return 0
    pattern = re.compile(rf"^{re.escape(prefix)}-(\d+)-.*\.npz$")
    found = [
        int(m.group(1)) for p in directory.glob(f"{prefix}-*.npz") if (m := pattern.match(p.name))
    ]
    return max(found, default=-1) + 1


def save_numbered(ep: Episode, directory: str | os.PathLike[str], prefix: str = "ep") -> Path:
    """Save ``ep`` in ``directory`` as ``<prefix>-<next index>-<scenario>.npz``, atomically and
    without ever replacing an existing file; returns the path."""
    directory = Path(directory)
    slug = scenario_slug(ep.scenario_name)
    index = next_index(directory, prefix)
    while True:
        path = directory / f"{prefix}-{index:06d}-{slug}.npz"
        try:
            return save_episode(ep, path, overwrite=False)
        except FileExistsError:
            index = max(index + 1, next_index(directory, prefix))


class EpisodeRecorder:
    """Episode files in ``out_dir``, named as :func:`save_numbered` does.

    Step by step: ``start(scenario, meta)``, then ``record(...)`` once per step, then
    ``finish(...)``. ``meta`` may hold ``source`` (default "synthetic"), ``participants``,
    ``seed`` and ``extra`` (see :class:`~cocarry.data.episode.Episode`). An episode built
    elsewhere (the episode loop's :meth:`~cocarry.data.episode_loop.EpisodeLoop.finish`) is
    written whole with :meth:`write`.
    """

    def __init__(self, out_dir: str | os.PathLike[str], *, prefix: str = "ep") -> None:
        if not re.fullmatch(r"[A-Za-z0-9_]+", prefix):
            raise ValueError(f"recorder prefix must be letters, digits or '_', got {prefix!r}")
        self.out_dir = Path(out_dir)
        self.out_dir.mkdir(parents=True, exist_ok=True)
        self.prefix = prefix
        self.written: list[Path] = []
        remove_stale_temp_files(self.out_dir)
        self._scenario: Scenario | None = None
        self._meta: dict[str, Any] = {}
        self._steps: list[tuple[np.ndarray, np.ndarray, float, float, np.ndarray | None]] = []

    @property
    def in_progress(self) -> bool:
        return self._scenario is not None

    def start(self, scenario: Scenario, meta: Mapping[str, Any] | None = None) -> None:
        if self.in_progress:
            raise RuntimeError("an episode is already being recorded: finish() or abort() it first")
        meta = checked_meta(meta)
        meta.setdefault("source", "synthetic")
        self._scenario, self._meta, self._steps = scenario, meta, []

    def record(
        self,
        state: np.ndarray,
        action: np.ndarray,
        reward: float,
        f_int: float,
        plan: np.ndarray | None = None,
    ) -> None:
        """One step: the state at its start, the joint action (clipped here), the reward and
        interaction force the step returned, and the plan chosen for it (optional)."""
        if not self.in_progress:
            raise RuntimeError("record() before start()")
        s = np.array(state, dtype=np.float64).reshape(-1)
        a = np.array(action, dtype=np.float64).reshape(-1)
        if s.shape != (6,) or a.shape != (4,):
            raise ValueError(
                f"record(): state must have 6 values and action 4, got {s.shape} and {a.shape}"
            )
        p = None if plan is None else np.array(plan, dtype=np.float64)
        self._steps.append((s, np.clip(a, -1.0, 1.0), float(reward), float(f_int), p))

    def abort(self) -> None:
        """Drop the episode being recorded."""
        self._scenario, self._meta, self._steps = None, {}, []

    def episode(self, outcome: str, final_state: np.ndarray) -> Episode:
        """The episode recorded so far, validated, without writing it (it stays in progress)."""
        sc = self._scenario
        if sc is None:
            raise RuntimeError("finish() before start()")
        if not self._steps:
            raise ValueError("finish(): no steps were recorded")
        states, actions, rewards, forces, plans = zip(*self._steps, strict=True)
        return Episode.from_rollout(
            sc,
            np.array(states),
            np.array(actions),
            np.array(rewards),
            outcome=outcome,
            final_state=np.asarray(final_state, dtype=np.float64),
            interaction_force=np.array(forces),
            plans=common_plans(plans),
            **self._meta,
        )

    def finish(self, outcome: str, final_state: np.ndarray) -> Path:
        """Validate and write the episode; returns its path. If writing fails the episode
        stays in progress, so ``finish`` can be retried (or ``abort`` called)."""
        path = self.write(self.episode(outcome, final_state))
        self.abort()
        return path

    def write(self, ep: Episode) -> Path:
        """Write a finished episode (atomically, under the next free name); returns its path."""
        path = save_numbered(ep, self.out_dir, self.prefix)
        self.written.append(path)
        return path
