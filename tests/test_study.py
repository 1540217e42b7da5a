"""User studies without a window: protocols, randomisation, plans and resume, trial files, and
the analysis (numbers checked by hand and against scipy)."""

from __future__ import annotations

import csv
import hashlib
import json
import math
from collections import Counter
from importlib import resources
from itertools import pairwise
from pathlib import Path

import numpy as np
import pytest
import yaml
from PIL import Image
from scipy import stats

from cocarry.data.episode import Episode, load_episode
from cocarry.eval import study
from cocarry.eval.study import (
    ParticipantStore,
    Responses,
    StudyError,
    analyze,
    balanced_latin_square,
    load_protocol,
    load_study,
    make_plan,
    parse_protocol,
    schedule,
    write_study_report,
)
from cocarry.sim.maps import get_map_set

# 3 x 7 x 3 = 63 configurations; six single-pose maps would do, but a real set tests more.
BASE = {
    "name": "t",
    "seed": 5,
    "map_sets": ["unseen"],
    "conditions": {"a": "idle", "b": "sim-human", "h": "human"},
    "blocks": [
        {"name": "A", "trials": {"a": 4, "h": 2}},
        {"name": "B", "trials": {"b": 4, "h": 2}},
    ],
}


def protocol(**changes) -> study.StudyProtocol:
    return parse_protocol({**BASE, **changes}, source="test.yaml")


def conditions(plan: study.StudyPlan) -> list[str]:
    return [t.condition for t in plan.trials]


# -- protocols ------------------------------------------------------------------------------


def test_the_shipped_example_is_the_papers_design() -> None:
    path = resources.files("cocarry").joinpath("studies/turing.yaml")
    p = load_protocol(Path(str(path)))
    assert p.map_sets == ("unseen", "train") and p.order == "counterbalanced"
    assert dict(p.conditions) == {
        "vrnn": "vrnn?pace=person",  # the human-like behaviour (issue 22)
        "rrt": "rrt?hesitate=true",
        "human": "human",
    }
    assert p.robot_conditions == ["vrnn", "rrt"] and p.partner_type("human") == "human"
    # 2 sections x 2 blocks x (10 planner + 5 confederate) = 60 trials (the paper's count)
    assert p.trials_per_participant == 60
    assert [i.scale for i in p.likert] == [7, 7]


def test_default_blocks_are_one_per_condition_and_map_files_resolve_next_to_the_protocol(
    tmp_path: Path,
) -> None:
    (tmp_path / "one.yaml").write_text("TABLE: [[0.5, 0.5, 0.0]]\nGOAL: [0.8, 0.5]\n")
    (tmp_path / "p.yaml").write_text(
        yaml.safe_dump(
            {
                "name": "x",
                "map_sets": "one.yaml",
                "conditions": {"a": "idle", "h": "human"},
                "trials_per_condition": {"a": 2, "h": 3},
                "scenarios": "independent",
            }
        )
    )
    p = load_protocol(tmp_path / "p.yaml")
    assert [(b.name, dict(b.trials)) for b in p.blocks] == [("a", {"a": 2}), ("h", {"h": 3})]
    assert p.map_sets == ("one.yaml",) and p.map_paths == (str(tmp_path / "one.yaml"),)
    assert (p.countdown_s, p.outcome_s, p.max_steps, p.fps, p.order) == (
        3.0,
        1.5,
        1000,
        30.0,
        "blocked",
    )


@pytest.mark.parametrize(
    "changes, message",
    [
        ({"colour": "red"}, "field 'colour': unknown key"),
        ({"order": "alphabetical"}, "field 'order': must be one of"),
        ({"map_sets": ["nowhere"]}, "field 'map_sets[0]': unknown map set"),
        ({"conditions": {"bad name": "idle"}}, "field 'conditions'"),
        (
            {"blocks": [{"name": "A", "trials": {"z": 1}}]},
            "field 'blocks[0].trials': unknown condition 'z'",
        ),
        (
            {"blocks": [{"name": "A", "trials": {"a": 0, "b": 1, "h": 1}}]},
            "'blocks[0].trials.a': must be an integer >= 1",
        ),
        (
            {"blocks": [{"name": "A", "trials": {"a": 1, "h": 1}}]},
            "condition(s) ['b'] have no trials",
        ),
        (
            {
                "blocks": [
                    {"name": "A", "trials": {"a": 2}},
                    {"name": "B", "trials": {"b": 1, "h": 1, "a": 1}},
                ],
                "conditions": {"a": "idle", "b": "idle", "h": "human"},
                "trials_per_condition": 2,
            },
            "not both",
        ),
        (
            {
                "blocks": [
                    {"name": "A", "trials": {"a": 2, "h": 1}},
                    {"name": "B", "trials": {"b": 1}},
                ]
            },
            "'paired' needs blocks of equal size",
        ),
        (
            {"likert": [{"id": "q", "text": "?", "scale": 10}]},
            "'likert[0].scale': must be an integer 2..9",
        ),
        (
            {"likert": [{"id": "q", "text": "?", "scale": 5.0}]},
            "'likert[0].scale': must be an integer >= 2",
        ),
        (
            {"likert": [{"id": "q", "text": "?"}, {"id": "q", "text": "!"}]},
            "item ids must be unique",
        ),
        ({"countdown_s": -1}, "'countdown_s': must be a number >= 0"),
        ({"fps": 0}, "'fps': must be a number > 0"),
        ({"version": 2}, "protocol version 1"),
    ],
)
def test_bad_protocols_name_the_file_and_field(changes: dict, message: str) -> None:
    with pytest.raises(StudyError) as exc:
        protocol(**changes)
    assert message in str(exc.value) and str(exc.value).startswith("test.yaml: ")


def test_missing_key_and_bad_yaml(tmp_path: Path) -> None:
    with pytest.raises(StudyError, match="field 'conditions': is required"):
        parse_protocol({"name": "x", "map_sets": ["train"]}, source="p.yaml")
    (tmp_path / "bad.yaml").write_text("name: [unclosed\n")
    with pytest.raises(StudyError, match="bad.yaml: invalid YAML"):
        load_protocol(tmp_path / "bad.yaml")


# -- randomisation ------------------------------------------------------------------------


def test_balanced_latin_squares() -> None:
    for n, rows in ((4, 4), (3, 6), (2, 2), (1, 1)):
        square = balanced_latin_square(n)
        assert len(square) == rows and all(sorted(r) == list(range(n)) for r in square)
        for position in range(n):  # every item equally often in every position
            assert set(Counter(r[position] for r in square).values()) == {rows // n}
        pairs = Counter((r[i], r[i + 1]) for r in square for i in range(n - 1))
        if n > 1:  # every ordered pair adjacent equally often (once for even n, twice for odd)
            assert len(pairs) == n * (n - 1) and set(pairs.values()) == {rows // n}
    assert balanced_latin_square(4)[0] == [0, 1, 3, 2]


def test_plans_are_reproducible_per_participant_and_seed() -> None:
    p = protocol()
    a, again = make_plan(p, "p01"), make_plan(p, "p01")
    assert [t.to_dict() for t in a.trials] == [t.to_dict() for t in again.trials]
    assert [t.seed for t in make_plan(p, "p02").trials] != [t.seed for t in a.trials]
    assert [t.seed for t in make_plan(p, "p01", seed=6).trials] != [t.seed for t in a.trials]
    # the documented seed: SeedSequence([seed, first 8 bytes of sha256(id), little endian])
    assert study.participant_hash("p01") == int.from_bytes(
        hashlib.sha256(b"p01").digest()[:8], "little"
    )
    assert [t.number for t in a.trials] == list(range(1, 13))


def test_blocked_order_keeps_blocks_together_with_balanced_counts() -> None:
    p = protocol(order="blocked")
    orders = set()
    for i in range(12):
        plan = make_plan(p, f"p{i:02d}")
        blocks = [t.block for t in plan.trials]
        assert blocks in (["A"] * 6 + ["B"] * 6, ["B"] * 6 + ["A"] * 6)
        orders.add(blocks[0])
        assert Counter(conditions(plan)) == {"a": 4, "b": 4, "h": 4}
        for t in plan.trials:
            assert t.partner_type == ("human" if t.condition == "h" else "robot")
    assert orders == {"A", "B"}  # the block order is random per participant


def test_counterbalanced_order_follows_the_latin_square_row_of_the_participant_number() -> None:
    p = protocol(
        order="counterbalanced",
        conditions={"a": "idle", "b": "idle", "c": "idle", "h": "human"},
        blocks=[{"name": n, "trials": {n.lower(): 2, "h": 1}} for n in "ABC"],
    )
    square = balanced_latin_square(3)  # 6 rows
    for number in (0, 1, 5, 6, 13):
        plan = make_plan(p, f"s{number}")
        seen = [t.block for t in plan.trials][::3]
        assert seen == ["ABC"[i] for i in square[number % 6]]
    with pytest.raises(StudyError, match="end in a number"):
        make_plan(p, "alice")


def test_random_order_interleaves_blocks() -> None:
    p = protocol(order="random")
    interleaved = 0
    for i in range(6):
        plan = make_plan(p, f"p{i}")
        assert Counter(conditions(plan)) == {"a": 4, "b": 4, "h": 4}
        blocks = [t.block for t in plan.trials]
        interleaved += sum(x != y for x, y in pairwise(blocks)) > 1
    assert interleaved >= 5


def test_paired_scenarios_give_every_block_the_same_maps() -> None:
    plan = make_plan(protocol(), "p03")
    by_block = {b: sorted(t.configuration for t in plan.trials if t.block == b) for b in "AB"}
    assert by_block["A"] == by_block["B"] and len(set(by_block["A"])) == 6  # 6 distinct of 63
    assert all(t.scenario == get_map_set("unseen")[t.configuration] for t in plan.trials)
    independent = make_plan(protocol(scenarios="independent"), "p03")
    by_block = {
        b: sorted(t.configuration for t in independent.trials if t.block == b) for b in "AB"
    }
    assert by_block["A"] != by_block["B"]


def test_scenario_seed_study_gives_everyone_the_same_maps_in_their_own_order() -> None:
    p = protocol(scenario_seed="study")
    one, two = make_plan(p, "p01"), make_plan(p, "p02")
    assert sorted(t.configuration for t in one.trials) == sorted(
        t.configuration for t in two.trials
    )
    assert [t.configuration for t in one.trials] != [t.configuration for t in two.trials]
    mine = make_plan(protocol(), "p01"), make_plan(protocol(), "p02")
    assert sorted(t.configuration for t in mine[0].trials) != sorted(
        t.configuration for t in mine[1].trials
    )


def test_configurations_repeat_only_once_a_map_set_is_used_up() -> None:
    rng = np.random.default_rng(0)
    drawn = schedule._configurations(rng, 3, 7)
    assert sorted(drawn[:3]) == [0, 1, 2] and sorted(drawn[3:6]) == [0, 1, 2] and len(drawn) == 7


# -- a participant's files ----------------------------------------------------------------


def episode_for(trial: study.PlannedTrial, steps: int = 3, outcome: str = "timeout") -> Episode:
    sc = trial.scenario
    states = np.tile(np.r_[sc.table_init, 0.0, 0.0, 0.0], (steps + 1, 1))
    actions = np.tile([0.0, 0.0, 1.0, 0.0], (steps, 1))
    return Episode.from_rollout(
        sc,
        states,
        actions,
        np.zeros(steps),
        outcome=outcome,
        source="robot",
        participants=(trial.partner, "p01"),
        seed=trial.seed,
    )


def save(
    store: ParticipantStore,
    p: study.StudyProtocol,
    plan: study.StudyPlan,
    number: int,
    answer: str = "human",
):
    trial = plan.trials[number - 1]
    return store.save_trial(
        p,
        plan,
        trial,
        Responses(answer, 1.5),
        episode_for(trial),
        {"paused_s": 0.0},
        {"human_end": "keyboard (WASD)"},
    )


def test_plan_is_written_once_and_resumed_unchanged(tmp_path: Path) -> None:
    p = protocol()
    store = ParticipantStore(tmp_path, "p01")
    plan = store.open(p)
    text = store.plan_path.read_text()
    assert json.loads(text)["trials"][0] == plan.trials[0].to_dict()
    again = ParticipantStore(tmp_path, "p01").open(p)
    assert store.plan_path.read_text() == text and again.to_dict() == plan.to_dict()
    assert store.next_trial(plan).number == 1 and store.completed() == []


def test_resume_refuses_a_changed_protocol_or_seed(tmp_path: Path) -> None:
    store = ParticipantStore(tmp_path, "p01")
    store.open(protocol())
    with pytest.raises(StudyError, match=r"different protocol \(changed: order\).*new --out"):
        store.open(protocol(order="random"))
    with pytest.raises(StudyError, match="made with seed 5, not 6; resume with --seed 5"):
        store.open(protocol(), seed=6)
    with pytest.raises(StudyError, match="made with seed 5, not 7"):
        store.open(protocol(seed=7))
    assert store.open(protocol(description="comments and descriptions do not count")).seed == 5


def test_trials_are_saved_once_each_and_the_next_one_follows_the_plan(tmp_path: Path) -> None:
    p = protocol(likert=[{"id": "fluent", "text": "?", "scale": 5}])
    store = ParticipantStore(tmp_path, "p01")
    plan = store.open(p)
    trial = plan.trials[0]
    ep = episode_for(trial)
    with pytest.raises(
        StudyError, match="Likert answers for \\[\\], the protocol asks \\['fluent'\\]"
    ):
        store.save_trial(p, plan, trial, Responses("human", 1.0), ep, {}, {})
    with pytest.raises(StudyError, match="must be 1..5, got 6"):
        store.save_trial(p, plan, trial, Responses("human", 1.0, {"fluent": (6, 1.0)}), ep, {}, {})
    with pytest.raises(StudyError, match="answer must be one of"):
        store.save_trial(p, plan, trial, Responses("dog", 1.0, {"fluent": (3, 1.0)}), ep, {}, {})
    path = store.save_trial(
        p,
        plan,
        trial,
        Responses("robot", 2.25, {"fluent": (3, 0.5)}),
        ep,
        {"paused_s": 0.0},
        {"human_end": "keyboard (WASD)"},
    )
    record = json.loads(path.read_text())
    assert record["answer"] == {
        "partner": "robot",
        "response_time_s": 2.25,
        "correct": trial.partner_type == "robot",
    }
    assert record["condition"] == trial.condition and record["block"] == trial.block
    assert record["likert"] == {"fluent": {"value": 3, "scale": 5, "response_time_s": 0.5}}
    assert record["episode"]["file"] == "trial-001.npz" and record["episode"]["steps"] == 3
    saved = load_episode(tmp_path / "p01" / "trial-001.npz")
    assert saved.extra["study"]["condition"] == trial.condition and saved.n_steps == 3
    before = path.read_bytes()
    with pytest.raises(FileExistsError, match="never rewritten"):
        store.save_trial(p, plan, trial, Responses("human", 1.0, {"fluent": (1, 1.0)}), ep, {}, {})
    assert path.read_bytes() == before
    assert store.completed() == [1] and store.next_trial(plan).number == 2


def test_an_episode_without_its_answers_is_set_aside_not_replaced(tmp_path: Path) -> None:
    p = protocol()
    store = ParticipantStore(tmp_path, "p01")
    plan = store.open(p)
    json_path, npz_path = store.trial_paths(1)
    npz_path.write_bytes(b"from a crash between the two writes")
    save(store, p, plan, 1)
    aside = tmp_path / "p01" / "trial-001.incomplete-1.npz"
    assert aside.read_bytes() == b"from a crash between the two writes"
    assert load_episode(npz_path).n_steps == 3 and json_path.exists()
    assert store.completed() == [1]  # the aside file is no trial


def test_participant_ids_name_folders() -> None:
    with pytest.raises(StudyError, match="participant id"):
        ParticipantStore("out", "../p1")


# -- analysis -------------------------------------------------------------------------------

# Four participants; per participant 4 trials of each planner and 4 of the confederate, in
# blocks "V" (vrnn + 2 human) and "R" (rrt + 2 human). Trials judged human:
#   vrnn: 3, 2, 1, 2 of 4 -> shares .75 .5 .25 .5   rrt: 1, 0, 1, 0 of 4 -> .25 0 .25 0
# Hand: means .5 and .125, variances (ddof 1) 1/24 and 1/48, pooled sd^2 = 1/32,
# t = .375 / (sqrt(1/32) * sqrt(1/2)) = 3.0, df 6, d = .375 / sqrt(1/32) = 2.1213;
# Welch: same t (equal n), df = (1/64)^2 / (((1/96)^2 + (1/192)^2) / 3) = 5.4;
# paired differences .5 .5 0 .5: mean .375, sd .25, t = 3.0, df 3, d_z = 1.5.
VRNN_HUMAN = {"p1": 3, "p2": 2, "p3": 1, "p4": 2}
RRT_HUMAN = {"p1": 1, "p2": 0, "p3": 1, "p4": 0}


def record(
    participant: str,
    trial: int,
    condition: str,
    block: str,
    answer: str,
    *,
    success: bool = True,
    duration: float = 10.0,
    force: float = 5.0,
    likert: int | None = None,
) -> dict:
    kind = "human" if condition == "human" else "robot"
    return {
        "participant": participant,
        "trial": trial,
        "map_set": "unseen",
        "block": block,
        "condition": condition,
        "partner_type": kind,
        "answer": {"partner": answer, "response_time_s": 1.0},
        "likert": {}
        if likert is None
        else {"fluent": {"value": likert, "scale": 7, "response_time_s": 1.0}},
        "episode": {
            "success": success,
            "outcome": "success" if success else "obstacle",
            "duration_s": duration,
            "interaction_force_mean_abs": force,
            "interaction_force_p95_abs": 2 * force,
            "fluency": {"concurrent": 0.5, "functional_delay": 0.1},
        },
    }


def hand_made() -> list[dict]:
    rows = []
    for p in VRNN_HUMAN:
        n = 0
        for condition, block, judged in (("vrnn", "V", VRNN_HUMAN[p]), ("rrt", "R", RRT_HUMAN[p])):
            for i in range(4):
                n += 1
                # vrnn: trials 1-2 succeed in 8 s and 12 s; rrt: only trial 1, in 20 s
                success = i < 2 if condition == "vrnn" else i == 0
                rows.append(
                    record(
                        p,
                        n,
                        condition,
                        block,
                        "human" if i < judged else "robot",
                        success=success,
                        duration=[8.0, 12.0, 30.0, 30.0][i]
                        if condition == "vrnn"
                        else 20.0
                        if i == 0
                        else 30.0,
                        force=2.0 if condition == "vrnn" else 6.0,
                        likert=5 if condition == "vrnn" else 3,
                    )
                )
            for i in range(2):
                n += 1
                rows.append(
                    record(
                        p,
                        n,
                        "human",
                        block,
                        "human" if i == 0 else "robot",
                        duration=9.0,
                        force=1.0,
                    )
                )
    return rows


def test_analysis_numbers_by_hand_and_against_scipy() -> None:
    records = hand_made()
    a = analyze(records)
    assert a["conditions"] == ["human", "rrt", "vrnn"] and a["participants"] == [
        "p1",
        "p2",
        "p3",
        "p4",
    ]
    shares = {(s["participant"], s["condition"]): s["share_human"] for s in a["shares"]}
    assert [shares[p, "vrnn"] for p in VRNN_HUMAN] == [0.75, 0.5, 0.25, 0.5]
    assert [shares[p, "rrt"] for p in VRNN_HUMAN] == [0.25, 0.0, 0.25, 0.0]
    assert shares["p1", "human"] == 0.5  # 2 of its 4 confederate trials
    pc = a["per_condition"]
    assert pc["vrnn"]["share_human"]["mean"] == pytest.approx(0.5)
    assert pc["vrnn"]["share_human"]["std"] == pytest.approx(math.sqrt(1 / 24))
    assert pc["rrt"]["judged_human_pooled"] == pytest.approx(2 / 16)
    (comp,) = a["comparisons"]
    assert (comp["a"], comp["b"]) == ("rrt", "vrnn")  # alphabetical without a plan: rrt - vrnn
    shares_test = comp["participant_shares"]
    assert shares_test["student"]["t"] == pytest.approx(-3.0) and shares_test["student"]["df"] == 6
    assert shares_test["welch"]["t"] == pytest.approx(-3.0) and shares_test["welch"][
        "df"
    ] == pytest.approx(5.4)
    assert shares_test["cohens_d"] == pytest.approx(-3 / math.sqrt(2))
    ref = stats.ttest_ind([0.25, 0, 0.25, 0], [0.75, 0.5, 0.25, 0.5])
    assert shares_test["student"]["t"] == pytest.approx(ref.statistic) and shares_test["student"][
        "p"
    ] == pytest.approx(ref.pvalue)
    assert shares_test["welch"]["p"] == pytest.approx(
        stats.ttest_ind([0.25, 0, 0.25, 0], [0.75, 0.5, 0.25, 0.5], equal_var=False).pvalue
    )
    trial_test = comp["trial_answers"]
    x, y = [1] * 2 + [0] * 14, [1] * 8 + [0] * 8
    assert trial_test["n1"] == 16 and trial_test["student"]["t"] == pytest.approx(
        stats.ttest_ind(x, y).statistic
    )
    # hand: pooled variance (15 * 7/60 + 15 * 4/15) / 30 = 23/120; t = -.375 / sqrt(23/120 * 2/16)
    assert trial_test["student"]["t"] == pytest.approx(-0.375 / math.sqrt(23 / 120 / 8))
    pr = comp["paired_participants"]
    assert (pr["n"], pr["t"], pr["df"], pr["d_z"]) == (
        4,
        pytest.approx(-3.0),
        3,
        pytest.approx(-1.5),
    )
    # confusion, pooled: confederate trials 8 of 16 judged human; robots 10 of 32
    assert a["confusion_pooled"] == {"H/H": 8, "H/R": 10, "R/H": 8, "R/R": 22}
    assert a["accuracy"] == pytest.approx((8 + 22) / 48)
    p1v = next(r for r in a["confusion"] if r["participant"] == "p1" and r["block"] == "V")
    # p1, block V: vrnn 3 H + 1 R, confederate 1 H + 1 R, of 6 trials
    assert [p1v[c] for c in ("H/H", "H/R", "R/H", "R/R")] == pytest.approx(
        [100 / 6, 50, 100 / 6, 100 / 6]
    )
    assert all(
        sum(r[c] for c in ("H/H", "H/R", "R/H", "R/R")) == pytest.approx(100)
        for r in a["confusion"]
    )
    # task: vrnn 2 of 4 succeed per participant in 8 and 12 s; rrt 1 of 4 in 20 s
    assert (
        pc["vrnn"]["task"]["success_rate"] == 0.5
        and pc["vrnn"]["task"]["completion_time_mean_s"] == 10.0
    )
    assert (
        pc["vrnn"]["task"]["completion_time_std_s"] == 2.0
        and pc["rrt"]["task"]["success_rate"] == 0.25
    )
    assert pc["rrt"]["task"]["outcomes"]["obstacle"] == 12
    assert pc["vrnn"]["task"]["interaction_force_mean_abs"]["mean"] == 2.0
    assert pc["rrt"]["interaction_force_p95_abs"]["mean"] == 12.0
    assert pc["vrnn"]["likert"]["fluent"]["mean"] == 5 and pc["human"]["likert"] == {}


def test_undefined_statistics_are_none_not_nan() -> None:
    res = study.two_sample([0.5], [0.25, 0.75])
    assert res["student"] == {"t": None, "df": None, "p": None} and res["cohens_d"] is None
    same = study.two_sample([0.5, 0.5], [0.5, 0.5])
    assert same["welch"]["t"] is None and same["cohens_d"] is None


def test_report_files(tmp_path: Path) -> None:
    result = write_study_report(hand_made(), {}, tmp_path / "report")
    out = tmp_path / "report"
    names = sorted(p.name for p in out.iterdir())
    assert names == [
        "confusion.csv",
        "report.json",
        "report.md",
        "shares.csv",
        "shares_and_force.png",
        "task.csv",
        "tests.csv",
        "trials.csv",
        "turing_violin.png",
    ]
    assert sorted(Path(f).name for f in result["files"]) == names
    for png in ("turing_violin.png", "shares_and_force.png"):
        with Image.open(out / png) as img:
            assert img.format == "PNG" and img.size[0] > 300
    trials = list(csv.DictReader((out / "trials.csv").open()))
    assert (
        len(trials) == 48 and trials[0]["answer"] == "human" and trials[0]["likert_fluent"] == "5"
    )
    tests = list(csv.DictReader((out / "tests.csv").open()))
    student = next(r for r in tests if r["unit"] == "participant_shares" and r["test"] == "student")
    assert float(student["t"]) == pytest.approx(-3.0) and student["df"] == "6.0"
    md = (out / "report.md").read_text()
    assert (
        "| vrnn | robot | 4 | 16 | 50.0 % |" in md
        and "![turing_violin.png](turing_violin.png)" in md
    )
    assert (
        "| rrt | vrnn | participant_shares | student | 12.5 % | 50.0 % | 4 | 4 | -3.000 | 6.0 |"
        in md
    )
    assert json.loads((out / "report.json").read_text())["confusion_pooled"]["H/R"] == 10


def test_load_study_reads_participant_folders_and_names_bad_files(tmp_path: Path) -> None:
    p = protocol()
    for pid in ("p01", "p02"):
        store = ParticipantStore(tmp_path, pid)
        plan = store.open(p)
        save(store, p, plan, 1, "robot")
        save(store, p, plan, 2, "human")
    records, plans = load_study(tmp_path)
    assert [(r["participant"], r["trial"]) for r in records] == [
        ("p01", 1),
        ("p01", 2),
        ("p02", 1),
        ("p02", 2),
    ]
    assert set(plans) == {"p01", "p02"}
    one, _ = load_study(tmp_path / "p02")
    assert len(one) == 2
    a = analyze(records, plans)
    assert a["completion"]["p01"] == {"answered": 2, "planned": 12}
    assert a["conditions"] == [
        c for c in ("a", "b", "h") if c in {r["condition"] for r in records}
    ]  # protocol order
    bad = tmp_path / "p02" / "trial-002.json"
    data = json.loads(bad.read_text())
    data["answer"]["partner"] = "maybe"
    bad.write_text(json.dumps(data))
    with pytest.raises(StudyError, match=r"trial-002.json: field 'answer.partner' must be one of"):
        load_study(tmp_path)
    (tmp_path / "empty").mkdir()
    with pytest.raises(StudyError, match="no participant folders"):
        load_study(tmp_path / "empty")
