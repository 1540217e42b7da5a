"""The trajectory metrics on cases with hand-computed answers."""

from __future__ import annotations

import numpy as np
import pytest

from cocarry.eval.metrics import (
    frechet_distance,
    frechet_per_dim,
    gaussian_frechet,
    l2_distance,
    temporal_variance,
    unwrap_headings,
)


def test_l2_sums_distances_over_time_and_averages_over_samples():
    truth = np.zeros((2, 3))
    pred = np.array(
        [
            [[0.0, 0.0, 0.0], [3.0, 4.0, 0.0]],  # distances 0 and 5 -> 5
            [[1.0, 0.0, 0.0], [0.0, 0.0, 1.0]],  # distances 1 and 1 -> 2
        ]
    )
    assert l2_distance(pred, truth) == pytest.approx(3.5)
    assert l2_distance(pred, pred) == 0.0  # one truth per prediction
    with pytest.raises(ValueError, match="truth must have shape"):
        l2_distance(pred, np.zeros((3, 3)))


def test_identical_sets_have_zero_frechet_distance():
    a = np.random.default_rng(0).normal(size=(50, 4, 3))
    assert frechet_distance(a, a) == pytest.approx(0.0, abs=1e-8)
    # fewer samples than dimensions: a singular covariance still gives 0
    b = a[:5]
    assert frechet_distance(b, b) == pytest.approx(0.0, abs=1e-6)


def test_shifted_sets_have_the_squared_shift_as_frechet_distance():
    a = np.random.default_rng(1).normal(size=(400, 5, 2))
    shift = np.array([3.0, -1.0])
    # same covariance, so only the mean term remains: 5 steps x (9 + 1)
    assert frechet_distance(a, a + shift) == pytest.approx(50.0, rel=1e-6)
    assert frechet_per_dim(a, a + shift) == pytest.approx([45.0, 5.0], rel=1e-6)


def test_gaussian_frechet_of_known_gaussians():
    # N(0, 1) vs N(0, 4) in 1-D: (1 - 2)^2 = 1; with a mean shift of 3 add 9
    one, four = np.eye(1), 4 * np.eye(1)
    assert gaussian_frechet(np.zeros(1), one, np.zeros(1), four) == pytest.approx(1.0)
    assert gaussian_frechet(np.zeros(1), one, np.array([3.0]), four) == pytest.approx(10.0)
    # diagonal covariances: sum of (sigma1 - sigma2)^2
    c1, c2 = np.diag([1.0, 9.0]), np.diag([4.0, 1.0])
    assert gaussian_frechet(np.zeros(2), c1, np.zeros(2), c2) == pytest.approx(1.0 + 4.0)


def test_temporal_variance_is_per_trajectory_then_averaged():
    trajs = np.array(
        [
            [[0.0, 1.0], [2.0, 1.0]],  # x varies (var 1), y constant
            [[5.0, 0.0], [5.0, 4.0]],  # x constant, y varies (var 4)
        ]
    )
    assert temporal_variance(trajs) == pytest.approx([0.5, 2.0])


def test_unwrap_headings_removes_wrap_jumps_and_aligns_to_reference():
    poses = np.array([[0.0, 0.0, 6.2], [0.0, 0.0, 0.05], [0.0, 0.0, 0.1]])
    th = unwrap_headings(poses)[:, 2]
    assert th == pytest.approx([6.2, 0.05 + 2 * np.pi, 0.1 + 2 * np.pi])
    th = unwrap_headings(poses, reference=0.0)[:, 2]
    assert th == pytest.approx([6.2 - 2 * np.pi, 0.05, 0.1])


def test_bad_shapes_are_rejected():
    with pytest.raises(ValueError, match="shapes differ"):
        frechet_distance(np.zeros((3, 4, 3)), np.zeros((3, 5, 3)))
    with pytest.raises(ValueError, match="non-finite"):
        temporal_variance(np.full((2, 3, 3), np.nan))


class _Oracle:
    """A plan source that returns the true future (plus an offset) n times: the protocol
    must then report L2 = |offset| x steps and FD = offset^2 x steps."""

    name, frame_step, history_frames = "oracle", 3, 9

    def __init__(self, episodes, offset):
        self.episodes, self.offset = episodes, np.asarray(offset, dtype=float)

    def plans(self, history, scenario, n, horizon, rng):
        for ep in self.episodes:
            hits = np.flatnonzero((ep.poses == history[-1]).all(axis=1))
            if len(hits):
                t = hits[0]
                future = ep.poses[t + 3 : t + 3 * horizon + 1 : 3] + self.offset
                return np.repeat(future[None], n, axis=0)
        raise AssertionError("history not from the episodes")


def test_plan_protocol_with_a_custom_source():
    from _motion_helpers import carry_episode, scenario
    from cocarry.eval.plans import evaluate_plans

    episodes = [carry_episode(i, 80, sc=scenario()) for i in range(2)]
    exact = evaluate_plans(
        _Oracle(episodes, [0, 0, 0]), episodes, n_samples=4, horizon_frames=30, start_every=20
    )
    s = exact.summary
    assert s["starts"] == 2 * len(range(9, 81 - 30, 20)) and s["frame_step"] == 3
    assert s["l2"] == pytest.approx(0.0, abs=1e-9) and s["fd_1e3"] == pytest.approx(0.0, abs=1e-6)
    assert s["variance"] == pytest.approx(s["variance_truth"])
    shifted = evaluate_plans(
        _Oracle(episodes, [3, 4, 0]), episodes, n_samples=4, horizon_frames=30, start_every=20
    )
    s = shifted.summary
    assert s["l2"] == pytest.approx(5.0 * 10)  # 10 plan poses, 5 px each
    assert s["fd_1e3_per_dim"]["x"] * 1e3 == pytest.approx(9.0 * 10, rel=1e-6)
    assert s["fd_1e3_per_dim"]["y"] * 1e3 == pytest.approx(16.0 * 10, rel=1e-6)
    assert len(shifted.panels) == 1  # both episodes share one map: one figure panel


def test_gaussian_frechet_of_singular_covariances_is_real_and_exact():
    """Two trajectories in 180 dimensions give rank-1 covariances a a^T and b b^T, whose
    product's square root sqrtm cannot take; Tr sqrtm(S1 S2) is |a . b| exactly."""
    rng = np.random.default_rng(0)
    a, b = rng.normal(size=180), rng.normal(size=180)
    fd = gaussian_frechet(np.zeros(180), np.outer(a, a), np.zeros(180), np.outer(b, b))
    assert fd == pytest.approx(a @ a + b @ b - 2 * abs(a @ b), rel=1e-6)
    runs = rng.normal(size=(2, 60, 3))
    assert frechet_distance(runs, runs) == pytest.approx(0.0, abs=1e-6)
