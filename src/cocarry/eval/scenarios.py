"""Where a sweep's scenarios come from: a dataset split (with ground truth) or a map set."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from cocarry.data.dataset import episode_files, load_split
from cocarry.sim.maps import get_map_set

# Short names of the paper's test conditions -> dataset splits.
SPLIT_ALIASES = {"holdout": "test_holdout", "unseen": "unseen_map"}


def split_scenarios(data_dir: str | Path, split: str, n: int | None = None) -> tuple[list[dict], list[str]]:
    """Scenarios and files of a dataset split's demonstrations, cycled to ``n`` if given."""
    split = SPLIT_ALIASES.get(split, split)
    files = episode_files(data_dir, split)
    if not files:
        raise FileNotFoundError(
            f"dataset {data_dir} has no episodes in split {split!r}; build one with "
            f"`cocarry data build --out {data_dir}`"
        )
    episodes = load_split(data_dir, split)
    n = len(files) if n is None else n
    picks = [i % len(files) for i in range(n)]
    return [episodes[i].scenario.to_dict() for i in picks], [str(files[i]) for i in picks]


def map_scenarios(map_set: str, n: int, seed: int) -> list[dict]:
    """``n`` scenarios sampled from a map set (name or YAML path) with ``seed``."""
    ms = get_map_set(map_set)
    rng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(0x5CE,)))
    return [ms.sample(rng).to_dict() for _ in range(n)]


def resolve_scenarios(maps: str, n: int | None, seed: int, data_dir: str | Path | None) -> tuple[list[dict], list[str | None]]:
    """``holdout``/``unseen`` (or any split name prefixed ``split:``) read the dataset's
    demonstrations; anything else is a map set name or a map YAML file."""
    if maps in SPLIT_ALIASES or maps.startswith("split:"):
        if data_dir is None:
            raise ValueError(f"--maps {maps} takes scenarios from a dataset: pass --data DIR")
        scen, files = split_scenarios(data_dir, maps.removeprefix("split:"), n)
        return scen, list(files)
    scen = map_scenarios(maps, 20 if n is None else n, seed)
    return scen, [None] * len(scen)
