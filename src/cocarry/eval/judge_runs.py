"""Both judges of human-likeness on saved runs (``cocarry eval likeness``).

Given a reference of human-human episodes and groups of runs (each an ``eval teams --out``
directory, or any directory of episode files), :func:`judge_runs` scores every group with

- the classifier of :mod:`cocarry.eval.humanlike`: its held-out AUC against the reference for
  both judges (``perceivable`` and ``all``), the share taken for human-human and the features
  that give the group away;
- optionally the motion judge of :mod:`cocarry.eval.motion_judge` (the paper's model of real
  people): each group's per-trajectory motion error and whether its median lies within the
  reference's spread.

Two references answer two questions:

- the human-human demonstrations of a dataset (:data:`JUDGE_SPLITS` of ``--data``, as
  ``cocarry reproduce`` judges): "does this team move like the pairs the model learned from?"
  Runs on other configurations than the demonstrations' differ from them by their maps too,
  so even pairs of people score above 0.5 there (a pair of ``sim-human`` strangers on the
  built-in unseen maps: about 0.55-0.59, ``docs/experiments.md``);
- pairs of people on the very configurations the robot played (an ``eval teams`` run with a
  person in the robot's place, same ``--maps`` and ``--seed``: the same scenarios, and the
  same person at the human end, whose random stream does not depend on the robot's): a matched
  reference, where only the robot end differs and 0.5 is the floor.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from cocarry.data.dataset import load_files, load_split, npz_files
from cocarry.data.episode import Episode, EpisodeError
from cocarry.eval.humanlike import human_likeness
from cocarry.eval.scenarios import dataset_split

# The dataset splits whose demonstrations are the human-human reference by default, as in
# ``cocarry reproduce``: every split the planners are not trained on.
JUDGE_SPLITS = ("val", "test_holdout", "unseen_map")


def episode_dir(path: Path) -> Path:
    """Where ``path``'s episode files lie: ``path/episodes`` for an ``eval teams --out``
    directory, else ``path``. ValueError naming ``path`` when it is not a directory."""
    path = Path(path)
    if not path.is_dir():
        raise ValueError(f"{path}: not a directory of episodes (an `eval teams --out` directory)")
    sub = path / "episodes"
    return sub if sub.is_dir() else path


def load_runs(
    path: Path, skip_bad: bool = False, bad: list[EpisodeError] | None = None
) -> list[Episode]:
    """Every episode file of :func:`episode_dir` of ``path``, in file-name order
    (:func:`~cocarry.data.dataset.load_files`: a corrupt file raises its
    :class:`EpisodeError`, which names it, unless ``skip_bad``; then it goes to ``bad``).
    ValueError naming the directory when it holds no episode."""
    folder = episode_dir(path)
    episodes = load_files(npz_files(folder), skip_bad, bad)
    if not episodes:
        raise ValueError(f"{folder}: no episode files (*.npz) to judge")
    return episodes


def reference_splits(spec: str) -> tuple[str, ...]:
    """The dataset splits named by ``data:SPLIT[,SPLIT...]`` (``data:holdout`` etc. as in
    ``eval teams --maps``; ``data:`` alone: :data:`JUDGE_SPLITS`). ValueError naming the
    value when it is not that form or names an unknown split."""
    if spec == "data:":
        return JUDGE_SPLITS
    if not spec.startswith("data:"):
        raise ValueError(f"{spec!r} is not of the form data:SPLIT[,SPLIT...]")
    splits = []
    for name in spec.removeprefix("data:").split(","):
        split = dataset_split(f"data:{name}")
        assert split is not None  # the prefix is there
        splits.append(split)
    return tuple(dict.fromkeys(splits))


def load_reference(
    spec: str | None,
    data: Path | None,
    skip_bad: bool = False,
    bad: list[EpisodeError] | None = None,
) -> tuple[str, list[Episode]]:
    """A description and the episodes of the human-human reference: ``spec`` a directory of
    episodes, or ``data:SPLIT[,SPLIT...]`` of the dataset ``data`` (None: the dataset's
    :data:`JUDGE_SPLITS`). Errors name ``--reference`` or ``--data``."""
    if spec is None or spec.startswith("data:"):
        if data is None:
            raise ValueError(
                "--reference: give --data DATASET (its demonstrations are the reference) or a "
                "directory of human-human episodes"
            )
        try:
            splits = reference_splits(spec or "data:")
        except ValueError as exc:
            raise ValueError(f"--reference: {exc}") from None
        episodes = [e for s in splits for e in load_split(data, s, skip_bad, bad)]
        if not episodes:
            raise ValueError(f"--data {data}: no demonstrations in {', '.join(splits)}")
        return f"demonstrations ({', '.join(splits)}) of {data}", episodes
    return str(spec), load_runs(Path(spec), skip_bad, bad)


def judge_runs(
    reference: Sequence[Episode],
    groups: Mapping[str, Sequence[Episode]],
    *,
    seed: int = 0,
    folds: int = 5,
    repeats: int = 10,
    motion: bool = False,
    reference_name: str = "reference",
) -> dict[str, Any]:
    """Every group judged against ``reference``: ``groups`` (per name ``episodes`` and
    ``success_rate``), ``human_likeness`` (:func:`~cocarry.eval.humanlike.human_likeness`,
    keyed by group) and, with ``motion``, ``motion_judge``
    (:func:`~cocarry.eval.motion_judge.judge_groups` with the reference as
    ``reference_name``, which no group may be called). Same inputs and seed, same numbers."""
    if reference_name in groups:
        raise ValueError(f"a group may not be called {reference_name!r}: that is the reference")
    out: dict[str, Any] = {
        "groups": {
            name: {
                "episodes": len(eps),
                "success_rate": sum(e.outcome == "success" for e in eps) / max(len(eps), 1),
            }
            for name, eps in groups.items()
        },
        "human_likeness": human_likeness(
            reference, groups, seed=seed, folds=folds, repeats=repeats
        ),
    }
    if motion:
        from cocarry.eval.motion_judge import judge_groups  # loads torch and the paper's model

        out["motion_judge"] = judge_groups(
            {reference_name: reference, **groups}, reference=reference_name
        )
    return out
