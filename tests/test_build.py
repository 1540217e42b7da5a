"""The synthetic dataset: design, reproducibility, resume and refuse, and the CLI."""

import json
from collections import Counter

import numpy as np
import pytest

from cocarry.data.build import DEFAULT_DESIGN, DatasetMismatchError, Design, build_dataset, plan
from cocarry.data.dataset import SPLITS, episode_files, read_manifest
from cocarry.data.episode import load_episode, save_episode
from cocarry.sim.maps import get_map_set
from cocarry.ui import cli

TINY = Design(n_pool=6, n_holdout=2, n_unseen=2, train_pairs=2, test_pairs=1)


def arrays(root):
    """Every episode's arrays by split/file name, without the creation time stamp."""
    out = {}
    for split in SPLITS:
        for path in episode_files(root, split):
            a = load_episode(path).to_arrays()
            del a["created"]
            out[f"{split}/{path.name}"] = a
    return out


def assert_same(a, b):
    assert a.keys() == b.keys()
    for name in a:
        for key in a[name]:
            np.testing.assert_array_equal(a[name][key], b[name][key], err_msg=f"{name}:{key}")


def test_the_default_plan_follows_the_paper():
    slots = plan(0)
    by_split = Counter(s.split for s in slots)
    assert by_split == {"train": 271, "val": 68, "test_holdout": 15, "unseen_map": 15}
    pool = [s for s in slots if s.group == "pool"]
    per_config = Counter(s.config for s in pool)
    assert len(per_config) == 63 and set(per_config.values()) == {5, 6}
    assert {s.config for s in pool if s.split == "train"} == set(range(63))  # stratified
    for c in range(63):  # each configuration is played by every training pair
        assert {s.pair for s in pool if s.config == c} == set(range(5))
    train_people = {p for s in pool for p in s.participants}
    assert train_people == {f"p{i:02d}" for i in range(10)}
    for split, maps in (("test_holdout", "train"), ("unseen_map", "unseen")):
        test = [s for s in slots if s.split == split]
        assert {s.map_set for s in test} == {maps} and len({s.config for s in test}) == 15
        people = {p for s in test for p in s.participants}
        assert len(people) == 6 and not people & train_people
    assert plan(0) == slots and plan(1) != slots
    assert DEFAULT_DESIGN.n_pool == 339


def test_same_seed_same_arrays_whatever_the_workers_and_other_seeds_differ(tmp_path):
    one = build_dataset(tmp_path / "a", 3, workers=1, progress=False, design=TINY)
    two = build_dataset(tmp_path / "b", 3, workers=2, progress=False, design=TINY)
    assert one["counts"] == {"train": 5, "val": 1, "test_holdout": 2, "unseen_map": 2}
    assert one["dyads"] == two["dyads"] and one["complete"] is True
    assert_same(arrays(tmp_path / "a"), arrays(tmp_path / "b"))
    build_dataset(tmp_path / "c", 4, workers=1, progress=False, design=TINY)
    a, c = arrays(tmp_path / "a"), arrays(tmp_path / "c")
    assert a.keys() != c.keys() or any(not np.array_equal(a[k]["states"], c[k]["states"]) for k in a)
    ep = load_episode(episode_files(tmp_path / "a", "train")[0])
    assert ep.success and ep.source == "synthetic" and ep.extra["dataset_seed"] == 3


def test_a_rerun_resumes_and_another_seed_is_refused(tmp_path):
    root = tmp_path / "ds"
    first = build_dataset(root, 3, workers=1, progress=False, design=TINY)
    before = arrays(root)
    lost = episode_files(root, "train")[:3] + episode_files(root, "unseen_map")[:1]
    kept = episode_files(root, "val")[0]
    stamp = load_episode(kept).created
    for path in lost:
        path.unlink()
    (root / "train" / ".ep-000099-x.npz.12345-0badc0de.tmp").write_bytes(b"half a file")  # killed writer
    again = build_dataset(root, 3, workers=2, progress=False, design=TINY)
    assert_same(before, arrays(root))
    assert load_episode(kept).created == stamp  # untouched, not regenerated
    assert again["dyads"] == first["dyads"]
    assert not list((root / "train").glob(".*.tmp"))
    with pytest.raises(DatasetMismatchError, match="seed=3.*seed=4"):
        build_dataset(root, 4, workers=1, progress=False, design=TINY)
    with pytest.raises(DatasetMismatchError, match="quick"):
        build_dataset(root, 3, workers=1, progress=False, quick=True)
    assert_same(before, arrays(root))


def test_episodes_of_unknown_origin_are_not_mixed_in(tmp_path):
    source = tmp_path / "ds"
    build_dataset(source, 3, workers=1, progress=False, design=TINY)
    stranger = tmp_path / "other"
    save_episode(load_episode(episode_files(source, "train")[0]), stranger / "train" / "mine.npz")
    with pytest.raises(DatasetMismatchError, match="unknown origin"):
        build_dataset(stranger, 3, workers=1, progress=False, design=TINY)


def test_quick_build_from_the_command_line(tmp_path, capsys):
    out = tmp_path / "quick"
    code = cli.main(["data", "build", "--out", str(out), "--seed", "11", "--quick", "--no-progress", "--json"])
    assert code == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["counts"] == {"train": 32, "val": 8, "test_holdout": 5, "unseen_map": 5}
    manifest = read_manifest(out)
    assert manifest["seed"] == 11 and manifest["config"]["quick"] is True
    overall = manifest["dyads"]["overall"]
    assert overall["demonstrations"] == 50 and overall["attempts"] >= 50
    assert 0.5 <= overall["success_rate"] <= 1.0
    assert set(manifest["participants"]) == {f"p{i:02d}" for i in range(22)}
    names = {load_episode(p).scenario_name.split("/")[0] for p in episode_files(out, "unseen_map")}
    assert names == {"unseen"} and len(get_map_set("unseen")) == 63
    # the same command again: nothing to do, same result
    assert cli.main(["data", "build", "--out", str(out), "--seed", "11", "--quick", "--no-progress"]) == 0
    assert "dyad success rate" in capsys.readouterr().out
    assert cli.main(["data", "build", "--out", str(out), "--seed", "12", "--quick", "--no-progress"]) == 2
    assert "Refusing to mix" in capsys.readouterr().err
