"""The human-likeness classifier: AUC arithmetic and its behaviour on separable/identical sets;
its two judges (perceivable, all), and the features it says separate the classes."""

from dataclasses import replace

import numpy as np
import pytest

from _data_helpers import episode
from cocarry.eval.humanlike import (
    FEATURE_LABELS,
    FEATURE_SETS,
    FEATURES,
    PERCEIVABLE,
    ROBOT_ONLY,
    feature_matrix,
    human_likeness,
    judge_features,
    out_of_fold_probabilities,
    planner_stream,
    roc_auc,
)
from cocarry.eval.report import _turing, _turing_features


def test_auc_known_cases():
    assert roc_auc([1, 1, 0, 0], [0.9, 0.8, 0.2, 0.1]) == 1.0
    assert roc_auc([1, 1, 0, 0], [0.1, 0.2, 0.8, 0.9]) == 0.0
    assert roc_auc([1, 0, 1, 0], [0.5, 0.5, 0.5, 0.5]) == 0.5
    # one inversion out of 2 x 2 pairs
    assert roc_auc([1, 1, 0, 0], [0.9, 0.3, 0.5, 0.1]) == pytest.approx(0.75)
    with pytest.raises(ValueError):
        roc_auc([1, 1], [0.1, 0.2])


def test_separable_sets_are_told_apart_and_identical_ones_are_not():
    rng = np.random.default_rng(0)
    a = rng.normal(0, 1, (60, 5))
    b = rng.normal(0, 1, (60, 5))
    y = np.r_[np.ones(60), np.zeros(60)]
    same = out_of_fold_probabilities(np.r_[a, b], y, np.random.default_rng(1))
    assert abs(roc_auc(y, same) - 0.5) < 0.15
    shifted = out_of_fold_probabilities(np.r_[a + 3, b], y, np.random.default_rng(1))
    assert roc_auc(y, shifted) > 0.97


def _noise(seed: int, n_hh: int = 60, n_robot: int = 30) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    return rng.normal(0, 1, (n_hh, len(FEATURES))), rng.normal(0, 1, (n_robot, len(FEATURES)))


@pytest.mark.parametrize("planted", ["accel_std", "fint_abs_p95"])
@pytest.mark.parametrize("robot_shift", [-2.0, 2.0])
def test_a_planted_feature_is_found_as_the_top_importance_with_its_sign(planted, robot_shift):
    hh, robot = _noise(3)
    j = FEATURES.index(planted)
    robot[:, j] += robot_shift
    s = judge_features(hh, {"X": robot}, seed=0)["X"]
    for variant in ("perceivable", "all"):
        v = s["variants"][variant]
        top = v["importance"][0]
        assert top["feature"] == planted, variant
        assert v["auc"] > 0.75 and top["auc_drop"] > 0.2
        # human-human rows are class 1: a feature higher in robot runs pulls towards "robot"
        assert np.sign(top["coef"]) == -np.sign(robot_shift) and top["coef_sd"] < abs(top["coef"])
        # a feature of pure noise costs almost nothing when shuffled
        assert all(abs(f["auc_drop"]) < 0.05 for f in v["importance"][1:]), variant
        drops = [f["auc_drop"] for f in v["importance"]]
        assert drops == sorted(drops, reverse=True)
        assert {f["feature"] for f in v["importance"]} == set(FEATURE_SETS[variant])
    means = s["feature_means"]
    assert np.sign(means["robot"][planted] - means["human_human"][planted]) == np.sign(robot_shift)


def test_the_perceivable_judge_never_uses_what_only_the_robot_end_knows():
    assert not set(PERCEIVABLE) & set(ROBOT_ONLY)
    assert set(FEATURE_SETS["all"]) == set(FEATURES) and len(FEATURES) == 14
    assert set(FEATURE_LABELS) == set(FEATURES)
    hh, robot = _noise(4)
    not_perceivable = [FEATURES.index(f) for f in FEATURES if f not in PERCEIVABLE]
    planted = robot.copy()
    planted[:, not_perceivable] += 5.0  # the robot end idles, jerks, pushes against the person
    plain = judge_features(hh, {"X": robot}, seed=2)["X"]["variants"]
    told = judge_features(hh, {"X": planted}, seed=2)["X"]["variants"]
    assert told["all"]["auc"] > 0.99 and told["all"]["importance"][0]["feature"] not in PERCEIVABLE
    assert told["perceivable"] == plain["perceivable"]  # the same numbers, exactly
    assert abs(told["perceivable"]["auc"] - 0.5) < 0.2


def test_perceivable_features_do_not_change_with_the_robot_ends_actions():
    """The robot end's pushes replaced, the table's motion and the interaction force kept: only
    the features outside the perceivable set move."""
    eps = [episode(n=40, seed=s) for s in range(8)]
    idle_robot = []
    for ep in eps:
        actions = ep.actions.copy()
        actions[:, :2] = 0.0
        idle_robot.append(replace(ep, actions=actions))
    before, after = feature_matrix(eps), feature_matrix(idle_robot)
    cols = [FEATURES.index(f) for f in PERCEIVABLE]
    np.testing.assert_array_equal(before[:, cols], after[:, cols])
    for f in ROBOT_ONLY:
        assert not np.array_equal(before[:, FEATURES.index(f)], after[:, FEATURES.index(f)]), f
    result = human_likeness(eps, {"idle robot": idle_robot}, seed=0)["idle robot"]
    v = result["variants"]
    assert v["all"]["auc"] == 1.0 and v["all"]["importance"][0]["feature"] in ROBOT_ONLY
    assert {f["feature"] for f in v["perceivable"]["importance"]} == set(PERCEIVABLE)
    assert result["feature_means"]["robot"]["robot_idle"] == 1.0


def test_same_seed_same_numbers_and_the_all_judge_is_the_plain_classifier():
    hh, robot = _noise(5, n_robot=20)
    robot[:, FEATURES.index("speed_mean")] += 0.8
    runs = {"A": robot, "B": robot[::-1] * 1.1}
    first = judge_features(hh, runs, seed=7)
    assert judge_features(hh, runs, seed=7) == first
    other = judge_features(hh, runs, seed=8)
    assert (
        other["A"]["variants"]["all"]["importance"] != first["A"]["variants"]["all"]["importance"]
    )
    x = np.r_[hh, robot]
    y = np.r_[np.ones(len(hh)), np.zeros(len(robot))]
    # a planner's numbers do not depend on the planners judged beside it
    assert judge_features(hh, {"A": robot}, seed=7)["A"] == first["A"]
    fold_rng = np.random.default_rng(np.random.SeedSequence(7, spawn_key=(planner_stream("A"),)))
    p = out_of_fold_probabilities(x, y, fold_rng, folds=5)
    assert first["A"]["variants"]["all"]["auc"] == roc_auc(y, p)
    assert first["A"]["variants"]["all"]["judged_human_share"] == np.mean(p[len(hh) :] > 0.5)
    assert first["A"]["folds"] == 5 and first["A"]["n_robot"] == 20
    with pytest.raises(ValueError, match="needs >= 2"):
        judge_features(hh, {"C": robot[:1]})
    with pytest.raises(ValueError, match="needs folds >= 2"):
        judge_features(hh, {"A": robot}, folds=1)


def test_the_report_shows_both_judges_beside_the_paper_and_the_top_features_direction():
    hh, robot = _noise(6)
    robot[:, FEATURES.index("speed_mean")] += 2.0
    hh[:, FEATURES.index("speed_mean")] += 35.0
    robot[:, FEATURES.index("speed_mean")] += 35.0
    metrics = {"human_likeness": judge_features(hh, {"VRNN": robot, "Dec-RRT": robot * 0.9})}
    table = _turing(metrics)
    rows = [r for r in table.splitlines() if r.startswith("| VRNN") or r.startswith("| Dec-RRT")]
    assert len(rows) == 4
    for planner, paper in (("VRNN", "45 %"), ("Dec-RRT", "22 %")):
        for variant in ("perceivable", "all"):
            row = next(r for r in rows if r.startswith(f"| {planner} | {variant} |"))
            auc = metrics["human_likeness"][planner]["variants"][variant]["auc"]
            assert f"| {auc:.3f} |" in row and f"| {paper} |" in row
    features = _turing_features(metrics, top=2)
    vrnn = metrics["human_likeness"]["VRNN"]["feature_means"]
    line = next(r for r in features.splitlines() if r.startswith("| VRNN | perceivable |"))
    assert "team speed (`speed_mean`)" in line
    assert (
        f"VRNN {vrnn['robot']['speed_mean']:.3g} vs human pairs "
        f"{vrnn['human_human']['speed_mean']:.3g} px/s" in line
    )
    assert len(features.splitlines()) == 2 + 2 * 2 * 2
    # every feature's row keeps the table's six columns (no "|" inside a label or unit)
    every = _turing_features(metrics, top=len(FEATURES)).splitlines()
    assert len(every) == 2 + 2 * (len(PERCEIVABLE) + len(FEATURES))
    assert all(row.count("|") == 7 for row in every)
