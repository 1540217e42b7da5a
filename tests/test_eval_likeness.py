"""``cocarry eval likeness``: both judges of human-likeness on saved runs, from the command line
(references of either kind, JSON, figures, the motion judge) and its errors."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from _data_helpers import scenario, simulate
from cocarry.data.dataset import add_episode, write_manifest
from cocarry.data.episode import Episode, save_episode
from cocarry.eval.judge_runs import JUDGE_SPLITS, judge_runs, load_runs, reference_splits
from cocarry.ui import cli


def _episode(seed: int, strength: float, outcome: str = "success") -> Episode:
    """Both ends push towards +x at ``strength`` with their own noise: a team's speed is set by
    ``strength``, so two strengths are told apart and one strength is not."""
    rng = np.random.default_rng(seed)
    n = 150
    actions = np.clip(rng.normal(0.0, 0.3, (n, 4)) + [strength, 0.0, strength, 0.0], -1, 1)
    sc = scenario()
    return Episode.from_rollout(
        sc, simulate(sc, actions), actions, np.zeros(n), outcome=outcome, source="synthetic"
    )


def _write(folder: Path, episodes: list[Episode], teams_layout: bool = False) -> Path:
    target = folder / "episodes" if teams_layout else folder
    for i, ep in enumerate(episodes):
        save_episode(ep, target / f"ep-{i:05d}.npz")
    return folder


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("likeness")
    reference = [_episode(i, 0.5) for i in range(30)]
    ds = root / "ds"
    for i, ep in enumerate(reference):
        add_episode(ds, JUDGE_SPLITS[i % len(JUDGE_SPLITS)], ep)
    add_episode(ds, "train", _episode(999, 0.9))  # not a reference split: must be left out
    write_manifest(ds, seed=0)
    return {
        "root": root,
        "ds": ds,
        "pairs": _write(root / "pairs", reference),
        # an `eval teams --out` layout, two of its 20 runs failed
        "same": _write(
            root / "same",
            [_episode(100 + i, 0.5, "obstacle" if i < 2 else "success") for i in range(20)],
            teams_layout=True,
        ),
        "fast": _write(root / "fast", [_episode(200 + i, 0.9) for i in range(20)]),
    }


def _cli(argv: list[str], capsys) -> tuple[int, str, str]:
    try:
        code = cli.main([str(a) for a in argv])
    except SystemExit as exc:
        code = exc.code
    out, err = capsys.readouterr()
    return code, out, err


def test_a_different_team_is_told_apart_and_a_team_like_the_reference_is_not(runs, capsys):
    out_json = runs["root"] / "l.json"
    code, out, err = _cli(
        [
            "eval",
            "likeness",
            runs["same"],
            f"quick={runs['fast']}",
            "--data",
            runs["ds"],
            "--json",
            out_json,
            "--repeats",
            "2",
        ],
        capsys,
    )
    assert code == 0, err
    result = json.loads(out_json.read_text())
    assert result["reference"]["episodes"] == 30  # the train split's episode is not a reference
    assert set(result["groups"]) == {"same", "quick"}  # named after the directory, or NAME=DIR
    assert result["groups"]["same"] == {"episodes": 20, "success_rate": 0.9}
    hl = result["human_likeness"]
    for variant in ("perceivable", "all"):
        assert hl["quick"]["variants"][variant]["auc"] > 0.95
        assert hl["same"]["variants"][variant]["auc"] < 0.75
    top = hl["quick"]["variants"]["perceivable"]["importance"][0]["feature"]
    assert top in ("speed_mean", "accel_std", "path_efficiency", "speed_cv")
    assert "motion_judge" not in result
    assert "| quick | 20 | 100.0 % | perceivable" in out  # the Markdown report on stdout


def test_a_directory_reference_the_motion_judge_and_the_figures(runs, capsys):
    fig = runs["root"] / "fig" / "l.png"
    argv = ["eval", "likeness", runs["fast"], "--reference", runs["pairs"], "--motion"]
    argv += ["--figure", fig, "--json", runs["root"] / "m.json", "--repeats", "2"]
    code, out, err = _cli(argv, capsys)
    assert code == 0, err
    result = json.loads((runs["root"] / "m.json").read_text())
    assert result["reference"] == {"source": str(runs["pairs"]), "episodes": 30}
    judge = result["motion_judge"]
    assert judge["reference"] == "reference" and set(judge["groups"]) == {"reference", "fast"}
    assert judge["groups"]["fast"]["n"] == 20 and np.isfinite(judge["groups"]["fast"]["median"])
    for path in (fig, fig.with_name("l_motion.png")):
        assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and path.stat().st_size > 10_000
    assert "Motion under the paper's model" in out


def test_same_seed_same_numbers_and_the_seed_moves_the_folds(runs):
    ref, group = load_runs(runs["pairs"]), {"same": load_runs(runs["same"])}
    a, b = (judge_runs(ref, group, seed=3, repeats=2) for _ in range(2))
    assert a == b
    c = judge_runs(ref, group, seed=4, repeats=2)
    assert c["human_likeness"] != a["human_likeness"]


def test_reference_splits():
    assert reference_splits("data:") == JUDGE_SPLITS
    assert reference_splits("data:holdout,unseen,holdout") == ("test_holdout", "unseen_map")
    with pytest.raises(ValueError, match="unknown dataset split 'tarin'"):
        reference_splits("data:tarin")


def test_corrupt_episodes_are_named_and_skippable(runs, capsys, tmp_path):
    group = _write(tmp_path / "g", [_episode(300 + i, 0.5) for i in range(4)])
    (group / "ep-00009.npz").write_bytes(b"not an npz")
    argv = ["eval", "likeness", group, "--reference", runs["pairs"], "--repeats", "1"]
    code, out, err = _cli(argv, capsys)
    assert code == 2 and "ep-00009.npz" in err and "Traceback" not in err
    code, out, err = _cli([*argv, "--skip-bad"], capsys)
    assert code == 0, err
    assert "skipped a bad episode file" in out and "ep-00009.npz" in out
    assert "| g | 4 | 100.0 % |" in out


@pytest.mark.parametrize(
    "argv, message",
    [
        (["{same}"], "--reference: give --data DATASET"),
        (["{same}", "--data", "{ds}", "--reference", "data:tarin"], "unknown dataset split"),
        (["{same}", "--reference", "{root}/nothere"], "nothere: not a directory"),
        (["{same}", "--reference", "{root}"], "no episode files"),
        (["a={same}", "a={fast}", "--reference", "{pairs}"], "given twice"),
        (["reference={same}", "--reference", "{pairs}"], "may not be called 'reference'"),
        (["={same}", "--reference", "{pairs}"], "expected DIR or NAME=DIR"),
    ],
    ids=["no reference", "bad split", "missing", "empty", "twice", "reserved", "no name"],
)
def test_bad_input_is_one_line_naming_it(runs, capsys, argv, message):
    filled = [a.format(**{k: str(v) for k, v in runs.items()}) for a in argv]
    code, out, err = _cli(["eval", "likeness", *filled], capsys)
    assert code == 2, err
    assert message in err and "Traceback" not in err
    assert len([line for line in err.splitlines() if "error:" in line]) == 1, err


def test_runs_too_short_for_the_motion_judge_still_get_the_classifier(runs, capsys, tmp_path):
    short = [
        Episode.from_rollout(
            e.scenario,
            e.all_states[:60],
            e.actions[:59],
            np.zeros(59),
            outcome="success",
            source="synthetic",
        )
        for e in load_runs(runs["fast"])
    ]
    group = _write(tmp_path / "short", short)
    argv = ["eval", "likeness", group, "--reference", runs["pairs"], "--motion", "--repeats", "1"]
    code, out, err = _cli([*argv, "--figure", tmp_path / "s.png"], capsys)
    assert code == 0, err
    assert (tmp_path / "s_motion.png").exists()  # the reference's scores are drawn
    assert "| short | 0 (+20 too short) |" in out
    argv[4] = str(group)  # a reference too short as well: nothing to draw, and it says so
    code, out, err = _cli([*argv, "--figure", tmp_path / "t.png"], capsys)
    assert code == 0, err
    assert (tmp_path / "t.png").exists() and not (tmp_path / "t_motion.png").exists()
    assert "no motion figure" in out
