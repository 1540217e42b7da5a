"""The motion judge: the paper's model of real people scoring how a trajectory moved
(cocarry.eval.motion_judge), its per-window part in cocarry.models.paper against the authors'
numbers, the report's section and ``cocarry data info --motion-error``."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from cocarry.data.dataset import add_episode, create_dataset_dir, write_manifest
from cocarry.data.episode import Episode
from cocarry.data.episode_loop import run_episode
from cocarry.eval import motion_judge as mj
from cocarry.eval import report
from cocarry.models import paper
from cocarry.models.checkpoint import load_model
from cocarry.partners.simulated import Population
from cocarry.sim import dynamics
from cocarry.sim.maps import get_map_set
from cocarry.sim.scenario import Scenario
from cocarry.ui import cli

GOLDEN = np.load(Path(__file__).parent / "data" / "paper_golden.npz")
SPAN = paper.PAPER_CONFIG.length * paper.PAPER_CONFIG.frame_skip  # 120 frames per window


@pytest.fixture(scope="module")
def net() -> paper.PaperVRNN:
    return mj.judge_model()


@pytest.fixture(scope="module")
def demo() -> Episode:
    """A human-human demonstration as the dataset makes them: two simulated people of the
    default population carry the table on a training map."""
    pop = Population(0)
    ep = run_episode(
        get_map_set("train")[0],
        pop.person("p00", "robot", np.random.default_rng(0)),
        pop.person("p01", "human", np.random.default_rng(100)),
        max_steps=1000,
    )
    assert ep.success and ep.n_steps > 3 * SPAN
    return ep


def with_states(ep: Episode, states: np.ndarray) -> Episode:
    """The same scenario with other states (T + 1, 6); actions cut or kept to T rows."""
    n = len(states) - 1
    actions = ep.actions[:n] if len(ep.actions) >= n else np.zeros((n, 4))
    return Episode.from_rollout(
        ep.scenario, states, actions, np.zeros(n), outcome=ep.outcome, source="synthetic"
    )


def resimulated(ep: Episode, actions: np.ndarray) -> Episode:
    """``actions`` played from the episode's first state through the real dynamics."""
    states = np.zeros((len(actions) + 1, 6))
    states[0] = ep.states[0]
    for t, a in enumerate(actions):
        states[t + 1] = dynamics.step(states[t : t + 1], a[None, :])[0][0]
    return with_states(ep, states)


# -- the per-window part, with the model ------------------------------------------------------


def test_motion_part_of_the_golden_reconstruction(net):
    """recon_motion is the motion features' share of the authors' per-window reconstruction:
    computed from their decoder outputs it matches, and the ego part is the rest."""
    x = torch.from_numpy(GOLDEN["inputs"])
    out = load_model("paper").paper.window(x)
    sq = (GOLDEN["det_dec"].astype(np.float64) - GOLDEN["inputs"]) ** 2
    want_motion = sq[..., :4].sum(axis=(1, 2)) / 8
    np.testing.assert_allclose(out.recon_motion.numpy(), want_motion, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(
        (out.recon - out.recon_motion).numpy(), sq[..., 4:].sum(axis=(1, 2)) / 8, rtol=1e-4
    )
    np.testing.assert_allclose(out.recon.numpy(), GOLDEN["det_recon"], rtol=1e-4, atol=1e-4)
    assert (want_motion < 0.1 * GOLDEN["det_recon"]).all()  # the ego terms dominate the loss
    # the judge's copy without subnormal weights scores the same, in any batch size
    for batch in (1, 2, 4096):
        np.testing.assert_allclose(net.motion_error(x, batch=batch), want_motion, rtol=1e-4)
    with pytest.raises(ValueError, match=r"shape \(B, T, 8\)"):
        net.motion_error(np.zeros((2, 24, 4)))


def test_windows_follow_the_authors_cut(demo):
    for w in range(3):  # a trajectory of exactly one window gives the authors' input window
        sc = Scenario(
            table_init=GOLDEN["poses"][w][0],
            goal=GOLDEN["goal"][w],
            obstacles=GOLDEN["obstacles"][w][: GOLDEN["n_obstacles"][w]],
            obstacle_sizes=np.full((int(GOLDEN["n_obstacles"][w]), 2), 50.0),
        )
        got = paper.trajectory_windows(GOLDEN["poses"][w], sc)
        assert got.shape == (1, 24, 8)
        np.testing.assert_allclose(got[0], GOLDEN["inputs"][w], rtol=1e-4, atol=1e-4)
    poses, sc = demo.poses, demo.scenario
    every = paper.trajectory_windows(poses, sc)
    assert every.shape == (len(poses) - SPAN, 24, 8)  # one window at every start frame
    for i in (0, 1, 4, 7, len(poses) - SPAN - 1):
        want = paper.step_features(poses[i : i + SPAN + 1 : 5], sc)
        np.testing.assert_allclose(every[i], want.astype(np.float32))
    np.testing.assert_array_equal(paper.trajectory_windows(poses, sc, stride=5), every[::5])
    assert paper.trajectory_windows(poses[:SPAN], sc).shape == (0, 24, 8)


# -- the per-trajectory judge -----------------------------------------------------------------


def test_a_demonstration_scores_small_and_perturbed_motion_scores_worse(demo, net):
    """A simulated pair's carry is forecast well; the same carry with 2 px of tracking noise
    on every pose, or played at twice the speed, is not. Replaying the demonstration's own
    actions through the dynamics reproduces its score."""
    states = demo.all_states.copy()
    states[:, :2] += np.random.default_rng(1).normal(0.0, 2.0, (len(states), 2))
    jittered = with_states(demo, states)
    faster = with_states(demo, demo.all_states[::2])
    replayed = resimulated(demo, demo.actions)
    score, noisy, fast, again = mj.motion_error([demo, jittered, faster, replayed], net)
    # Independent 2 px noise alone adds about 24 steps x 2 axes x 2 (2 px)^2 / 8 = 48.
    assert np.isfinite(score) and 0 < score < 48
    assert noisy > score + 30 and fast > 3 * score
    assert again == pytest.approx(score, rel=1e-9)


def test_same_trajectories_same_scores_and_short_ones_none(demo, net):
    short = with_states(demo, demo.all_states[:SPAN])  # 120 poses: not one window
    first = mj.motion_error([demo, short], net)
    assert np.isfinite(first[0]) and np.isnan(first[1])
    np.testing.assert_array_equal(mj.motion_error([demo, short], mj.judge_model()), first)
    np.testing.assert_array_equal(mj.motion_error([demo, short], load_model("paper")), first)
    sparse = mj.motion_error([demo], net, stride=5)[0]
    assert sparse != first[0] and sparse == pytest.approx(first[0], rel=0.1)


def test_only_the_paper_model_judges():
    with pytest.raises(ValueError, match=r"needs the paper's model.*vrnn_default"):
        mj.judge_model(load_model())


def test_summary_and_spread():
    s = mj.summarise([*range(1, 101), np.nan])
    assert s["n"] == 100 and s["n_unscored"] == 1
    assert s["median"] == 50.5 and s["mean"] == 50.5
    assert s["q25"] == pytest.approx(25.75) and s["q75"] == pytest.approx(75.25)
    assert s["p5"] == pytest.approx(5.95) and s["p95"] == pytest.approx(95.05)
    empty = mj.summarise([np.nan])
    assert empty["n"] == 0 and empty["median"] is None and empty["p95"] is None

    reference = np.arange(101.0)  # 5-95 %: 5..95, IQR: 25..75
    assert mj.spread_range(reference) == (5.0, 95.0)
    assert mj.spread_range(reference, "iqr") == (25.0, 75.0)
    assert mj.within_spread([50.0, 60.0, np.nan], reference) is True
    assert mj.within_spread([80.0, 90.0], reference) is True
    assert mj.within_spread([80.0, 90.0], reference, spread="iqr") is False
    assert mj.within_spread([96.0, 97.0, 1.0], reference) is False  # the median counts
    assert mj.within_spread([3.0], reference) is False
    assert mj.within_spread([np.nan], reference) is None
    assert mj.within_spread([3.0], [np.nan]) is None
    with pytest.raises(ValueError, match="unknown spread"):
        mj.spread_range(reference, "10-90")  # type: ignore[arg-type]


def test_runs_outside_the_spread_against_peoples_own_share():
    reference = np.arange(101.0)  # 5-95 %: 5..95
    like_people = [*np.linspace(10.0, 90.0, 18), 2.0, 99.0]  # 2 of 20 outside: people's 10 %
    t = mj.outside_test(like_people, reference)
    assert t["outside"] == pytest.approx(0.1) and t["expected"] == pytest.approx(0.1)
    assert t["within"] is True and t["p"] > 0.3
    # the same median, a heavy tail: 6 of 20 outside is more than chance allows
    tailed = [*np.linspace(30.0, 70.0, 14), *[120.0] * 6]
    assert mj.within_spread(tailed, reference) is True  # the median rule misses it
    t = mj.outside_test(tailed, reference)
    assert t["outside"] == pytest.approx(0.3) and t["within"] is False
    assert t["p"] == pytest.approx(0.011, abs=0.001)  # P(X >= 6), X ~ Binomial(20, 0.1)
    iqr = mj.outside_test(tailed, reference, spread="iqr")
    assert iqr["expected"] == pytest.approx(0.5) and iqr["outside"] == pytest.approx(0.3)
    assert iqr["within"] is True  # fewer outside the IQR than people's own half
    assert mj.outside_test([np.nan], reference) is None
    assert mj.outside_test([1.0], [np.nan]) is None


def test_groups_against_the_reference_and_the_report_section(demo, net, tmp_path):
    states = demo.all_states.copy()
    states[:, :2] += np.random.default_rng(2).normal(0.0, 4.0, (len(states), 2))
    shaky = with_states(demo, states)
    groups = {"human-human": [demo, demo], "steady": [demo], "shaky": [shaky, shaky]}
    judged = mj.judge_groups(groups, reference="human-human", model=net)
    g = judged["groups"]
    assert judged["reference"] == "human-human" and judged["spread"] == "5-95"
    assert g["human-human"]["within_reference"] is None
    assert g["human-human"]["within_reference_by_spread"] is None
    assert g["steady"]["within_reference"] is True and g["shaky"]["within_reference"] is False
    assert g["shaky"]["within_reference_by_spread"] == {"5-95": False, "iqr": False}
    assert g["human-human"]["runs_outside"] is None
    assert g["shaky"]["runs_outside"]["outside"] == 1.0 and not g["shaky"]["runs_outside"]["within"]
    assert g["steady"]["values"] == [pytest.approx(judged["reference_range"]["5-95"][0])]
    assert judged["reference_range"]["iqr"] == judged["reference_range"]["5-95"]  # two equal
    # the verdict follows the chosen rule, the other rule is reported beside it: with the
    # demonstration and the shaky carry as the reference, 1.5 px of noise (which adds about
    # 27) lies between the reference's 5th and 25th percentiles
    states[:, :2] = demo.all_states[:, :2] + np.random.default_rng(3).normal(
        0.0, 1.5, (len(states), 2)
    )
    spread = {"human-human": [demo, shaky], "middling": [with_states(demo, states)]}
    iqr = mj.judge_groups(spread, reference="human-human", model=net, spread="iqr")["groups"]
    assert iqr["middling"]["within_reference_by_spread"] == {"5-95": True, "iqr": False}
    assert iqr["middling"]["within_reference"] is False
    json.dumps(judged)  # metrics.json takes it as it is
    with pytest.raises(ValueError, match="reference group 'people'"):
        mj.judge_groups(groups, reference="people", model=net)

    metrics = {
        "motion_judge": judged,
        "human_likeness": {"steady": {"variants": {"perceivable": {"auc": 0.625}}}},
    }
    table = report._motion_judge(metrics)
    rows = {line.split(" | ")[0].strip("| "): line for line in table.splitlines()[2:]}
    assert set(rows) == set(groups)
    assert "| reference | reference |" in rows["human-human"]
    assert "| yes | yes |" in rows["steady"] and "| no | no |" in rows["shaky"]
    assert "perceivable 0.625" in rows["steady"]
    assert "100.0 % of runs (people: 10 %, p 0.010): no" in rows["shaky"]
    assert "0.0 % of runs (people: 10 %, p 1.000): yes" in rows["steady"]
    assert "5-95 % (the verdict) | median within human-human IQR |" in table
    assert f"{g['shaky']['median']:.1f}" in rows["shaky"]
    report.motion_figure(metrics, tmp_path / "motion.png")
    assert (tmp_path / "motion.png").stat().st_size > 1000


# -- cocarry data info --motion-error ---------------------------------------------------------


def test_data_info_prints_the_motion_error_per_split(demo, net, tmp_path, capsys):
    root = create_dataset_dir(tmp_path / "ds")
    add_episode(root, "train", demo)
    add_episode(root, "train", with_states(demo, demo.all_states[:SPAN]))  # too short
    write_manifest(root, seed=0)
    want = mj.motion_error([demo], net)[0]

    assert cli.main(["data", "info", str(root), "--motion-error", "--json"]) == 0
    info = json.loads(capsys.readouterr().out)["motion_error"]
    assert set(info) == {"train", "val", "test_holdout", "unseen_map", "all"}
    assert info["train"]["n"] == 1 and info["train"]["n_unscored"] == 1
    assert info["train"]["median"] == pytest.approx(want, rel=1e-9)
    assert info["val"]["n"] == 0 and info["val"]["median"] is None
    assert info["all"]["median"] == pytest.approx(want, rel=1e-9)

    assert cli.main(["data", "info", str(root), "--motion-error"]) == 0
    out = capsys.readouterr().out
    assert "motion error under the paper's model" in out
    section = out.split("motion error under the paper's model")[1]
    line = next(x for x in section.splitlines() if x.strip().startswith("train"))
    assert f"{want:.1f}" in line
    assert cli.main(["data", "info", str(root), "--json"]) == 0
    assert "motion_error" not in json.loads(capsys.readouterr().out)
