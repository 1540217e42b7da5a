"""The VRNN motion model: ego frame and features, shapes and masking, the fast path against
the torch model, incremental encoding, checkpoints."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from _motion_helpers import carry_episode, scenario, straight_poses
from cocarry.models import features as feat
from cocarry.models.checkpoint import (
    CheckpointError,
    build_net,
    load_model,
    model_payload,
    save_model,
)
from cocarry.models.motion import MotionModel
from cocarry.models.vrnn import VRNN, VRNNConfig
from cocarry.sim import footprint
from cocarry.sim.scenario import Scenario

SMALL = VRNNConfig(embed_hidden=16, coder_hidden=32, rnn_hidden=16, history=6, length=12)


def random_model(config: VRNNConfig = SMALL, seed: int = 0) -> MotionModel:
    """An untrained model with non-trivial standardisation (so folding it into the fast
    weights is exercised)."""
    torch.manual_seed(seed)
    net = VRNN(config)
    rng = np.random.default_rng(seed)
    net.set_normalization(
        x_mean=rng.normal(size=8),
        x_std=rng.uniform(0.5, 2, 8),
        y_mean=rng.normal(size=4) * 0.1,
        y_std=rng.uniform(0.5, 2, 4),
    )
    return MotionModel(net)


# ----------------------------------------------------------------------------- ego frame


@pytest.mark.parametrize("theta", [0.0, 0.7, math.pi / 2, 3.14, 5.0])
def test_goal_straight_ahead_reads_as_ahead(theta):
    x, y, dist = 300.0, 200.0, 150.0
    ahead = footprint.to_world(
        np.array([dist, 0.0]), np.array([x, y, theta])
    )  # the table's +u axis
    sc = Scenario(table_init=[x, y, theta], goal=ahead, obstacles=[], obstacle_sizes=[])
    u, v, ou, ov = feat.ego_vectors(np.array([x, y, theta]), sc) * feat.EGO_SCALE
    assert u == pytest.approx(dist) and v == pytest.approx(0.0, abs=1e-9)
    assert (ou, ov) == (0.0, 0.0)  # no obstacle: zero vector


def test_ego_frame_matches_the_placement_rule_on_screen():
    # theta = pi/2 is a quarter turn counter-clockwise on screen: forward points up (-y)
    sc = Scenario(
        table_init=[0, 0, 0],
        goal=[500.0, 100.0],
        obstacles=[[500.0, 400.0]],
        obstacle_sizes=[[50, 50]],
    )
    u, v, ou, ov = feat.ego_vectors(np.array([500.0, 300.0, math.pi / 2]), sc) * feat.EGO_SCALE
    assert (u, v) == pytest.approx((200.0, 0.0))  # goal 200 px up the screen = ahead
    assert (ou, ov) == pytest.approx((-100.0, 0.0))  # obstacle below = behind
    vec = np.array([[3.0, -4.0], [1.0, 2.0]])
    c, s = np.cos(0.4), np.sin(0.4)
    assert feat.from_ego(feat.to_ego(vec, c, s), c, s) == pytest.approx(vec)


def test_nearest_obstacle_is_by_centre_distance():
    obstacles = np.array([[100.0, 0.0], [0.0, 30.0]])
    nearest = feat.nearest_obstacle(np.array([[0.0, 0.0], [90.0, 0.0]]), obstacles)
    assert nearest.tolist() == [[0.0, 30.0], [100.0, 0.0]]


def test_features_round_trip_to_poses():
    ep = carry_episode(3, n_steps=80)
    x = feat.step_features(ep.poses, ep.scenario)
    assert x.shape == (80, 8)
    assert feat.integrate(ep.poses[0], x[:, :4]) == pytest.approx(ep.poses[1:], abs=1e-9)
    # features 4-7 are the ego vectors of the pose each step ends at
    assert x[:, 4:] == pytest.approx(feat.ego_vectors(ep.poses[1:], ep.scenario))


def test_integrate_wraps_theta_through_zero():
    poses = straight_poses(10, start=(100.0, 100.0, 6.25), omega=0.02)
    back = feat.integrate(poses[0], feat.pose_changes(poses))
    assert back == pytest.approx(poses[1:], abs=1e-9)
    assert (back[:, 2] >= 0).all() and (back[:, 2] < 2 * np.pi).all()


def test_subsample_keeps_the_newest_pose():
    poses = np.arange(10.0)[:, None] * np.ones(3)
    assert feat.subsample(poses, 3)[:, 0].tolist() == [0.0, 3.0, 6.0, 9.0]
    assert feat.subsample(poses[:9], 3)[:, 0].tolist() == [2.0, 5.0, 8.0]


# ----------------------------------------------------------------------------- model


def test_elbo_shapes_and_masking():
    torch.manual_seed(0)
    net = VRNN(SMALL)
    x = torch.randn(3, 12, 8)
    mask = torch.ones(3, 12)
    mask[1, 7:] = 0.0
    noise = torch.randn(3, 12, SMALL.z_dim)
    recon, kl = net.elbo_terms(x, mask, noise)
    assert recon.shape == kl.shape == (3, 12)
    assert (recon[1, 7:] == 0).all() and (kl[1, 7:] == 0).all()
    # padding comes after the real steps, so what it holds cannot change their losses
    x2 = x.clone()
    x2[1, 7:] = 1e3
    recon2, kl2 = net.elbo_terms(x2, mask, noise)
    assert torch.equal(recon2, recon) and torch.equal(kl2, kl)
    assert (kl >= -1e-6).all()
    # residual targets: the first step has no previous change, so only its KL counts
    assert (recon[:, 0] == 0).all() and (kl[:, 0] > 0).all()
    absolute = VRNN(VRNNConfig(**{**SMALL.to_dict(), "residual": False}))
    assert (absolute.elbo_terms(x, mask, noise)[0][:, 0] > 0).all()


def test_residual_targets_are_changes_of_changes():
    net = VRNN(SMALL)
    x = torch.arange(24.0).reshape(1, 3, 8)
    assert net.targets(x)[0].tolist() == [[0.0, 1, 2, 3], [8.0, 8, 8, 8], [8.0, 8, 8, 8]]


def test_rollout_shapes_and_seeding():
    model = random_model()
    sc = scenario()
    hist = straight_poses(20)
    a = model.rollout(hist, sc, 5, 7, rng=1)
    assert a.shape == (5, 7, 3) and np.isfinite(a).all()
    assert ((a[..., 2] >= 0) & (a[..., 2] < 2 * np.pi)).all()
    assert np.array_equal(a, model.rollout(hist, sc, 5, 7, rng=1))
    assert not np.array_equal(a, model.rollout(hist, sc, 5, 7, rng=2))
    with pytest.raises(ValueError, match="rng"):
        model.rollout(hist, sc, 5, 7)
    with pytest.raises(ValueError, match="noise must have shape"):
        model.rollout(hist, sc, 5, 7, noise=np.zeros((5, 6, SMALL.z_dim)))


@pytest.mark.parametrize("threads", [1, 2])
def test_fast_path_equals_torch_model(threads):
    model = random_model(VRNNConfig(), seed=1)  # the default architecture
    model.engine.threads = threads
    sc = Scenario(
        table_init=[240, 300, 3.14],
        goal=[960, 180],
        obstacles=[[480, 300], [700, 100]],
        obstacle_sizes=[[50, 50], [50, 50]],
    )
    hist = straight_poses(40)
    noise = model.noise(33, 90, rng=5)  # odd count: uneven chunks and an odd last row
    fast = model.rollout(hist, sc, 33, 90, noise=noise)
    ref = model.rollout_torch(hist, sc, 33, 90, noise=noise)
    assert fast == pytest.approx(ref, abs=2e-3)  # px / rad after 90 float32 steps
    ctx = model.encode(hist, sc)
    h_ref = model.net.encode(
        torch.as_tensor(model.history_features(hist, sc), dtype=torch.float32)[None]
    )
    assert ctx.h == pytest.approx(torch.stack(h_ref)[:, 0].numpy(), abs=1e-5)


def test_fast_path_equals_torch_model_for_the_trained_checkpoint():
    model = load_model()
    ep = carry_episode(5, 200)
    hist = ep.poses[100:131]
    noise = model.noise(33, 90, rng=1)
    fast = model.rollout(hist, ep.scenario, 33, 90, noise=noise)
    assert np.abs(fast[:, -1, :2] - hist[-1, :2]).max() > 50  # it moves: a meaningful comparison
    assert fast == pytest.approx(
        model.rollout_torch(hist, ep.scenario, 33, 90, noise=noise), abs=2e-3
    )


def test_fast_rollout_without_obstacles_and_with_a_single_pose():
    model = random_model()
    sc = Scenario(table_init=[240, 300, 3.14], goal=[960, 180], obstacles=[], obstacle_sizes=[])
    pose = np.array([[240.0, 300.0, 3.14]])
    noise = model.noise(4, 5, rng=0)
    assert model.rollout(pose, sc, 4, 5, noise=noise) == pytest.approx(
        model.rollout_torch(pose, sc, 4, 5, noise=noise), abs=1e-3
    )


@pytest.mark.parametrize("frame_skip", [1, 3])
def test_incremental_state_equals_full_re_encoding(frame_skip):
    config = VRNNConfig(
        embed_hidden=16, coder_hidden=32, rnn_hidden=16, history=5, length=12, frame_skip=frame_skip
    )
    model = random_model(config, seed=2)
    ep = carry_episode(4, n_steps=60)
    state = model.incremental(ep.scenario)
    noise = model.noise(6, 8, rng=3)
    for t, pose in enumerate(ep.poses):
        state.observe(pose)
        if t in (0, 2, 7, 14, 15, 16, 40, 60):
            full = model.encode(ep.poses[: t + 1], ep.scenario)
            assert state.context.steps == full.steps == min(t // frame_skip, config.history)
            assert state.context.h == pytest.approx(full.h, abs=1e-5)
            assert state.rollout(6, 8, noise=noise) == pytest.approx(
                model.rollout(ep.poses[: t + 1], ep.scenario, 6, 8, noise=noise), abs=1e-3
            )


def test_incremental_state_needs_a_pose_first():
    state = random_model().incremental(scenario())
    with pytest.raises(ValueError, match="observe"):
        state.rollout(2, 3, rng=0)


# ----------------------------------------------------------------------------- checkpoints


def test_shipped_checkpoint_gives_finite_diverse_samples():
    model = load_model()  # the default
    assert model.config == VRNNConfig()
    sc = Scenario(
        table_init=[240, 300, 3.14],
        goal=[960, 300],
        obstacles=[[600, 300]],
        obstacle_sizes=[[50, 50]],
    )
    hist = np.stack([np.linspace(240, 290, 31), np.full(31, 300.0), np.full(31, 3.14)], axis=1)
    futures = model.rollout(hist, sc, 32, 90, rng=0)
    assert np.isfinite(futures).all()
    end = futures[:, -1, :2]
    assert end.std(axis=0).max() > 0.3  # px: the model's own (independent) draws differ
    assert np.abs(end - hist[-1, :2]).max() < 400  # and stay plausible for 3 s
    # the planner's draws (latents held with rho = 0.9) spread several px after 3 s
    held = model.rollout(hist, sc, 32, 90, noise=model.noise(32, 90, rng=0, correlation=0.9))
    assert np.isfinite(held).all() and held[:, -1, :2].std(axis=0).max() > 4.0
    assert np.abs(held[:, -1, :2] - hist[-1, :2]).max() < 400


def test_correlated_noise_is_standard_normal_with_the_asked_lag_one_correlation():
    model = random_model()
    iid = model.noise(4000, 40, rng=7)
    assert np.array_equal(
        model.noise(4000, 40, rng=7, correlation=0.0), iid
    )  # rho = 0: the model's draws
    ar = model.noise(4000, 40, rng=7, correlation=0.9)
    assert np.array_equal(ar[:, 0], iid[:, 0])
    assert ar.std() == pytest.approx(1.0, abs=0.02)
    assert ar[:, -1].std() == pytest.approx(1.0, abs=0.03)  # no drift in scale along the horizon
    lag1 = np.mean(ar[:, 1:] * ar[:, :-1])
    assert lag1 == pytest.approx(0.9, abs=0.02)
    assert np.allclose(
        model.noise(10, 5, rng=1, correlation=1.0), model.noise(10, 5, rng=1)[:, :1]
    )  # held
    with pytest.raises(ValueError, match="correlation"):
        model.noise(3, 4, rng=0, correlation=1.5)


def test_held_latents_spread_the_shipped_models_futures_wider():
    model = load_model()
    sc = Scenario(
        table_init=[240, 300, 3.14],
        goal=[960, 300],
        obstacles=[[600, 300]],
        obstacle_sizes=[[50, 50]],
    )
    hist = np.stack([np.linspace(240, 290, 31), np.full(31, 300.0), np.full(31, 3.14)], axis=1)

    def spread(correlation: float) -> float:
        futures = model.rollout(
            hist, sc, 64, 90, noise=model.noise(64, 90, rng=0, correlation=correlation)
        )
        return float(np.sqrt(futures[:, -1, :2].var(axis=0).sum()))

    assert spread(0.9) > 2.0 * spread(0.0)


def test_free_run_of_a_batch_of_scenes_equals_one_scene_at_a_time():
    net = random_model().net
    scenes = [  # goal, obstacles: two obstacles, none, one
        ([960.0, 180.0], [[480.0, 300.0], [700.0, 100.0]]),
        ([900.0, 420.0], []),
        ([300.0, 200.0], [[500.0, 250.0]]),
    ]
    gen = torch.Generator().manual_seed(0)
    h = [torch.randn(3, SMALL.rnn_hidden, generator=gen) for _ in range(SMALL.rnn_layers)]
    th = torch.tensor([3.14, 0.3, 5.0])
    state = torch.cat(
        [
            torch.tensor([[240.0, 300.0], [250.0, 310.0], [600.0, 200.0]]),
            th.cos()[:, None],
            th.sin()[:, None],
            torch.randn(3, 4, generator=gen),
        ],
        -1,
    )
    noise = torch.randn(3, 7, SMALL.z_dim, generator=gen)
    goal = torch.tensor([g for g, _ in scenes])
    obstacles = torch.full((3, 2, 2), math.inf)
    for i, (_, obs) in enumerate(scenes):
        obstacles[i, : len(obs)] = torch.tensor(obs).reshape(-1, 2)
    with torch.no_grad():
        batched = net.free_run(h, state, goal, obstacles, noise)
        for i, (g, obs) in enumerate(scenes):
            one = net.free_run(
                [h_l[i : i + 1] for h_l in h],
                state[i : i + 1],
                torch.tensor(g),
                torch.tensor(obs).reshape(-1, 2),
                noise[i : i + 1],
            )
            assert torch.allclose(batched[i : i + 1], one, atol=1e-4)


def test_free_running_error_is_the_prediction_paths_error():
    """rollout_terms against futures from the fast inference path (numba, its own feature
    code) of the same model, with the heading held (its decoded change set to 0) so that the
    (cos, sin) the loss reads and the poses the planner reads agree exactly."""
    model = random_model()
    with torch.no_grad():
        model.net.dec_out.weight[2:4] = 0.0
        model.net.dec_out.bias[2:4] = 0.0
        model.net.y_mean[2:4] = 0.0
    model = MotionModel(model.net)  # refold the fast path's weights
    ep = carry_episode(3, 60)
    cfg = model.config
    poses = ep.poses[10 : 10 + cfg.length + 1]
    noise = model.noise(1, cfg.length - cfg.history, rng=4)
    hist = poses[: cfg.history + 1].copy()
    hist[:, 2] = poses[cfg.history, 2]  # the heading the rollout keeps, from the start
    poses = np.concatenate([hist, poses[cfg.history + 1 :]])
    x = torch.tensor(feat.step_features(poses, ep.scenario), dtype=torch.float32)[None]
    future = model.rollout(hist, ep.scenario, 1, cfg.length - cfg.history, noise=noise)[0]

    def cs(p):
        return np.concatenate([p[:, :2], np.cos(p[:, 2:3]), np.sin(p[:, 2:3])], 1)

    truth = cs(poses[cfg.history :])
    pred = np.concatenate([truth[:1], cs(future)])
    std = model.net.x_std[:4].numpy()
    changes = (((np.diff(pred, axis=0) - np.diff(truth, axis=0)) / std) ** 2).sum()
    position = (((pred[1:, :2] - truth[1:, :2]) / 10.0) ** 2).sum()
    want = changes + position
    assert min(changes, position) > 0.01 * want  # both terms count
    obstacles = torch.tensor(ep.scenario.obstacles, dtype=torch.float32)[None]
    args = (
        torch.tensor(poses, dtype=torch.float32)[None],
        torch.tensor(ep.scenario.goal, dtype=torch.float32)[None],
        obstacles,
    )
    with torch.no_grad():
        got = model.net.rollout_terms(x, *args, torch.ones(1, cfg.length), torch.from_numpy(noise))
        padded = torch.ones(1, cfg.length)
        padded[0, -1] = 0.0
        none = model.net.rollout_terms(x, *args, padded, torch.from_numpy(noise))
    assert float(got[0]) == pytest.approx(want, rel=1e-3)
    assert float(none[0]) == 0.0  # a padded window has no free-running error

    # the energy score of two runs, from the fast path's futures: with e_a, e_b each run's
    # scaled error vector, (|e_a| + |e_b|) / 2 - |e_a - e_b| / 2
    noise2 = 4.0 * model.noise(1, cfg.length - cfg.history, rng=5)  # a run that differs
    future2 = model.rollout(hist, ep.scenario, 1, cfg.length - cfg.history, noise=noise2)[0]

    def error(fut):
        p = np.concatenate([truth[:1], cs(fut)])
        dc = (np.diff(p, axis=0) - np.diff(truth, axis=0)) / std
        return np.concatenate([dc, (p[1:, :2] - truth[1:, :2]) / 10.0], 1).ravel()

    ea, eb = error(future), error(future2)
    energy = 0.5 * (np.linalg.norm(ea) + np.linalg.norm(eb)) - 0.5 * np.linalg.norm(ea - eb)
    assert np.linalg.norm(ea - eb) > 0.02 * energy  # the two runs differ
    with torch.no_grad():
        full = torch.ones(1, cfg.length)
        n1, n2 = torch.from_numpy(noise), torch.from_numpy(noise2)
        got2 = model.net.rollout_terms(x, *args, full, n1, n2)
        same = model.net.rollout_terms(x, *args, full, n1, n1)
        padded2 = model.net.rollout_terms(x, *args, padded, n1, n2)
    assert float(got2[0]) == pytest.approx(energy, rel=1e-3)
    # one run twice: the score is the norm of its error, the square root of the squared one
    assert float(same[0]) == pytest.approx(float(np.sqrt(want)), rel=1e-3)
    assert float(padded2[0]) == 0.0


def test_checkpoint_round_trip(tmp_path):
    model = random_model()
    save_model(tmp_path / "best.pt", model.net, {"note": "test"})
    loaded = load_model(tmp_path)  # a run directory resolves to best.pt
    assert loaded.meta["note"] == "test"
    noise = model.noise(3, 4, rng=0)
    hist = straight_poses(10)
    assert np.array_equal(
        loaded.rollout(hist, scenario(), 3, 4, noise=noise),
        model.rollout(hist, scenario(), 3, 4, noise=noise),
    )


def test_incompatible_checkpoints_give_clear_errors(tmp_path):
    net = random_model().net
    payload = model_payload(net)
    wider = dict(payload, config={**payload["config"], "rnn_hidden": 32})
    with pytest.raises(
        CheckpointError, match=r"parameter 'rnn\.0\.weight_hh' has shape \(48, 16\)"
    ):
        build_net(wider, "wider.pt")
    twelve = dict(payload, config={**payload["config"], "x_dim": 12})
    with pytest.raises(CheckpointError, match="x_dim=12 but this cocarry's model uses 8"):
        build_net(twelve, "twelve.pt")
    with pytest.raises(CheckpointError, match="unknown field"):
        build_net(dict(payload, config={**payload["config"], "dropout": 0.1}), "x.pt")
    older = {k: v for k, v in payload["config"].items() if k != "residual"}
    with pytest.raises(CheckpointError, match=r"missing field\(s\) \['residual'\]"):
        build_net(dict(payload, config=older), "old.pt")
    with pytest.raises(CheckpointError, match="frame_skip=1, expected 3"):
        build_net(payload, "p.pt", expect={"frame_skip": 3})
    with pytest.raises(CheckpointError, match="format"):
        build_net({"weights": 1}, "other.pt")
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="junk.pt: not a loadable checkpoint"):
        load_model(junk)
    with pytest.raises(CheckpointError, match="no best.pt or last.pt"):
        load_model(tmp_path / "..")
