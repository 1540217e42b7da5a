"""`cocarry reproduce --quick` end to end: every table of the report is filled, and a second run
with the same seed gives the same numbers."""

import json

import pytest

from cocarry.ui.cli import main

PLANNERS = (
    "Dec-RRT",
    "VRNN",
    "VRNN-paper",
    "Diffusion",
    "Diffusion-H",
    "BC",
    "VRNN-person",
    "Dec-RRT-hesitating",
)
COPOLICIES = ("Diffusion", "Diffusion-H", "BC")


@pytest.mark.slow
@pytest.mark.timeout(900)  # two quick runs of 8 planners (about 4 min on 2 idle cores)
def test_quick_reproduce_writes_a_complete_report_and_repeats_itself(tmp_path, capsys):
    out = tmp_path / "repro"
    assert main(["reproduce", "--out", str(out), "--quick", "--workers", "2"]) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert set(metrics["table1_plans"]) == {
        f"{maps}/{source}"
        for maps in ("holdout", "unseen")
        for source in (
            "Centralized RRT",
            "VRNN",
            "Centralized RRT (step 5)",
            "VRNN-paper",
            "Centralized RRT (step 3)",
            *COPOLICIES,
        )
    }
    # each VRNN is scored at its own model's frame step, beside an RRT at the same step
    assert metrics["table1_plans"]["unseen/VRNN-paper"]["frame_step"] == 5
    assert metrics["table1_plans"]["unseen/Centralized RRT (step 5)"]["frame_step"] == 5
    # the co-policies at their policy step, beside an RRT at that step and the same starts
    for source in ("Centralized RRT (step 3)", *COPOLICIES):
        cell = metrics["table1_plans"][f"unseen/{source}"]
        assert cell["frame_step"] == 3 and cell["n_samples"] == 2
    assert (
        metrics["table1_plans"]["unseen/Diffusion"]["starts"]
        == metrics["table1_plans"]["unseen/Centralized RRT (step 3)"]["starts"]
    )
    for cell in metrics["table1_plans"].values():
        assert (
            cell["l2"] > 0 and cell["fd_1e3"] >= 0 and set(cell["variance"]) == {"x", "y", "theta"}
        )
    cells = metrics["table3_task"]
    # 2 map sets x 8 planners x 3 kinds of human partner (two simulated families, playback)
    assert set(cells) == {
        f"{maps}/{planner}/{human}"
        for maps in ("holdout", "unseen")
        for planner in PLANNERS
        for human in ("simulated", "paper-human", "playback")
    }
    assert metrics["planners"]["VRNN"] == "vrnn-offline?pace=lead"  # the paper's planner
    assert metrics["planners"]["VRNN-paper"] == "vrnn-offline?pace=lead&model=paper"
    assert metrics["planners"]["Diffusion-H"] == "diffusion-h-offline"
    assert metrics["planners"]["VRNN-person"] == "vrnn-offline?pace=person"
    assert metrics["planners"]["Dec-RRT-hesitating"].endswith("&hesitate=true")
    for cell in cells.values():
        assert cell["episodes"] == 2 and 0 <= cell["success_rate"] <= 1
    assert set(metrics["table2_trajectories"]) == set(cells)
    assert set(metrics["human_likeness"]) == set(PLANNERS)
    assert set(metrics["human_likeness_paper_human"]) == set(PLANNERS)
    for s in [*metrics["human_likeness"].values(), *metrics["human_likeness_paper_human"].values()]:
        assert set(s["variants"]) == {"perceivable", "all"}
        for v in s["variants"].values():
            assert 0 <= v["auc"] <= 1 and 0 <= v["judged_human_share"] <= 1
            assert v["importance"] and {"auc_drop", "coef", "coef_sd"} <= set(v["importance"][0])
        assert len(s["variants"]["perceivable"]["importance"]) == 8
        assert len(s["variants"]["all"]["importance"]) == 14
    report = (out / "report.md").read_text()
    likeness = report.split("\n## Human-likeness")[1].split("\n## ")[0]
    for planner, paper in (("VRNN", "45 %"), ("Dec-RRT", "22 %")):
        for variant in ("perceivable", "all"):
            auc = metrics["human_likeness"][planner]["variants"][variant]["auc"]
            assert f"| {planner} | {variant} | {auc:.3f} |" in likeness and paper in likeness
    assert "vs human pairs" in likeness
    auc = metrics["human_likeness_paper_human"]["VRNN-person"]["variants"]["perceivable"]["auc"]
    assert f"| VRNN-person | perceivable | {auc:.3f} |" in likeness
    assert "success_vs_likeness.png" in likeness
    for heading in (
        "Table I",
        "Table III",
        "Table II",
        "Human-likeness",
        "Interaction forces",
        "Time taken",
    ):
        assert heading in report
    assert "n/a (" not in report.split("## Table I")[1].split("## Table III")[0]
    for fig in (
        "plans_vs_ground_truth.png",
        "trajectories.png",
        "interaction_forces.png",
        "success_time.png",
        "success_vs_likeness.png",
    ):
        assert (out / "figures" / fig).stat().st_size > 1000
    assert len(list((out / "figures").glob("episode_*.gif"))) == 8  # one per planner
    assert metrics["seed"] == 0 and metrics["versions"]["cocarry"]

    # the motion judge: demonstrations of both test splits, the reference, and each planner
    judge = metrics["motion_judge"]
    groups = judge["groups"]
    assert judge["reference"] == "human-human" and judge["spread"] == "5-95"
    assert set(groups) == {
        "human-human/holdout",
        "human-human/unseen",
        "human-human",
        *PLANNERS,
    }
    assert groups["human-human"]["values"] == (
        groups["human-human/holdout"]["values"] + groups["human-human/unseen"]["values"]
    )
    lo, hi = judge["reference_range"]["5-95"]
    assert 0 < lo <= groups["human-human"]["median"] <= hi
    for name in PLANNERS:
        g = groups[name]
        assert g["n"] + g["n_unscored"] == 4  # 2 runs per cell x 2 map sets, sim-human
        if g["n"]:
            assert g["within_reference"] is (lo <= g["median"] <= hi)
            assert g["within_reference_by_spread"]["5-95"] is g["within_reference"]
    motion = report.split("\n## Motion under the paper's model")[1].split("\n## ")[0]
    for name, g in groups.items():
        assert f"| {name} | " in motion
        if g["median"] is not None:
            assert f"{g['median']:.1f}" in motion
    assert (out / "figures" / "motion_error.png").stat().st_size > 1000

    # same seed, same numbers: every experiment rerun from scratch into a new directory (the
    # dataset, whose determinism test_build checks, is shared to save time)
    again = tmp_path / "again"
    assert (
        main(
            [
                "reproduce",
                "--out",
                str(again),
                "--quick",
                "--workers",
                "1",
                "--data",
                str(out / "dataset"),
            ]
        )
        == 0
    )
    second = json.loads((again / "metrics.json").read_text())
    for table in (
        "table1_plans",
        "table3_task",
        "table2_trajectories",
        "human_likeness",
        "human_likeness_paper_human",
        "motion_judge",
    ):
        assert _without_timings(second[table]) == _without_timings(metrics[table]), table


def _without_timings(tree):
    """The tree with every ``wall_s`` entry (how long a part took) left out."""
    if isinstance(tree, dict):
        return {k: _without_timings(v) for k, v in tree.items() if k != "wall_s"}
    if isinstance(tree, list):
        return [_without_timings(v) for v in tree]
    return tree


def test_reproduce_train_uses_the_fast_preset_then_fine_tunes_it(tmp_path, monkeypatch):
    """--train must fit a laptop: the 10-minute ``fast`` schedule, not the paper's 200 epochs,
    then the ``rollout`` fine-tuning from that run and the ``energy`` one from that, as the
    shipped model was made. (The run stops right after the third training call; the pipeline
    itself is tested above.)"""
    import cocarry.eval.reproduce as reproduce
    import cocarry.models.training as training
    from cocarry.models.training_config import load_config

    class Stop(Exception):
        pass

    calls = []

    def fake_train(data_dir, run_dir, config=None, *, overrides=None, **kw):
        calls.append((run_dir, config, overrides))
        if len(calls) == 3:
            raise Stop

    monkeypatch.setattr(reproduce, "build_dataset", lambda *a, **k: {})
    monkeypatch.setattr(training, "train", fake_train)
    with pytest.raises(Stop):
        reproduce.reproduce(
            tmp_path, settings=reproduce.Settings.make(True, train=True, seed=3), progress=False
        )
    assert calls == [
        (tmp_path / "train", load_config("fast"), {"seed": 3, "epochs": 2}),
        (
            tmp_path / "finetune",
            load_config("rollout"),
            {"seed": 3, "epochs": 1, "init": str(tmp_path / "train")},
        ),
        (
            tmp_path / "spread",
            load_config("energy"),
            {"seed": 3, "epochs": 1, "init": str(tmp_path / "finetune")},
        ),
    ]
