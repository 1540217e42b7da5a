"""Co-policy training: windows agree with the live inputs, the loss goes down, exact
resumption after an interrupted run, configuration errors, and the train command line."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
import yaml

from _motion_helpers import carry_episode, write_dataset
from cocarry.models.checkpoint import read_checkpoint
from cocarry.models.copolicy import (
    EXECUTED,
    FRAME_STEP,
    HORIZON,
    load_policy,
    recent_inputs,
    step_actions,
)
from cocarry.models.policy_config import PolicyConfig, default_config, load_policy_config
from cocarry.models.policy_training import (
    episode_windows,
    mirror_episode,
    prepare_policy_data,
    train_policy,
)
from cocarry.sim import dynamics
from cocarry.ui.cli import main

TINY = {
    "d_model": 16,
    "layers": 1,
    "heads": 2,
    "bc_hidden": 16,
    "stride": 6,
    "batch_size": 32,
    "epochs": 4,
    "lr": 3e-3,
    "warmup_steps": 5,
    "ema_decay": 0.9,
    "log_every": 5,
}


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return write_dataset(tmp_path_factory.mktemp("data"), n_train=4, n_val=2, n_steps=90)


def tiny(model: str, **changes) -> PolicyConfig:
    return default_config(model).with_overrides(**{**TINY, **changes})


def test_training_windows_are_what_planning_sees():
    ep = carry_episode(3, n_steps=60)
    w = episode_windows(ep, stride=1)
    counts = [len(step_actions(ep.actions[p:])) for p in range(FRAME_STEP)]
    assert len(w["obs"]) == sum(counts)
    for frame in (0, 1, 5, 9, 40):
        i = sum(counts[: frame % FRAME_STEP]) + frame // FRAME_STEP  # phase-major order
        obs, human = recent_inputs(ep.states[: frame + 1], ep.actions[:frame, 2:], ep.scenario)
        np.testing.assert_allclose(w["obs"][i], obs, atol=1e-6)
        np.testing.assert_allclose(w["human"][i], human, atol=1e-6)
        np.testing.assert_allclose(
            w["actions"][i, EXECUTED], ep.actions[frame : frame + FRAME_STEP].mean(0), atol=1e-6
        )
    assert w["actions"].shape[1] == HORIZON
    assert len(episode_windows(ep, stride=3)["obs"]) == counts[0]


def test_a_mirrored_episode_is_the_same_carry_reflected_and_obeys_the_dynamics():
    ep = carry_episode(5, n_steps=60)
    m = mirror_episode(ep)
    height = ep.window[1]
    np.testing.assert_allclose(m.states[:, 1], height - ep.states[:, 1])
    np.testing.assert_allclose(np.cos(m.states[:, 2]), np.cos(ep.states[:, 2]), atol=1e-12)
    np.testing.assert_allclose(np.sin(m.states[:, 2]), -np.sin(ep.states[:, 2]), atol=1e-12)
    np.testing.assert_allclose(m.actions[:, [1, 3]], -ep.actions[:, [1, 3]])
    np.testing.assert_allclose(m.scenario.goal, [ep.goal[0], height - ep.goal[1]])
    # the mirrored actions drive the sim along the mirrored states
    for t in (0, 17, 44):
        nxt = dynamics.step(m.states[t : t + 1], m.actions[t][None])[0][0]
        np.testing.assert_allclose(
            nxt[[0, 1, 3, 4, 5]], m.states[t + 1, [0, 1, 3, 4, 5]], atol=1e-9
        )
        assert abs(np.sin(nxt[2] - m.states[t + 1, 2])) < 1e-9
    np.testing.assert_allclose(mirror_episode(m).states, ep.states, atol=1e-9)


def test_mirror_doubles_the_train_windows_only(dataset):
    plain = prepare_policy_data(dataset, tiny("bc"))
    mirrored = prepare_policy_data(dataset, tiny("bc", mirror=True))
    assert mirrored.info["windows"]["train"] == 2 * plain.info["windows"]["train"]
    assert mirrored.info["windows"]["val"] == plain.info["windows"]["val"]


def test_observation_noise_changes_training_and_is_seeded(dataset, tmp_path):
    def first_loss(name: str, noise: float) -> float:
        config = tiny("bc", epochs=1, obs_noise=noise)
        train_policy(dataset, tmp_path / name, config, progress=False, log=str)
        return json.loads((tmp_path / name / "history.json").read_text())[0]["train_loss"]

    noisy = first_loss("a", 0.5)
    assert noisy == first_loss("b", 0.5)
    assert noisy != first_loss("c", 0.0)


@pytest.mark.parametrize("model", ["diffusion", "bc"])
def test_loss_goes_down_and_the_run_loads_as_a_policy(dataset, tmp_path, model):
    summary = train_policy(dataset, tmp_path / "run", tiny(model), progress=False, log=str)
    history = json.loads((tmp_path / "run" / "history.json").read_text())
    assert summary["epochs"] == 4 and len(history) == 4
    assert history[-1]["train_loss"] < history[0]["train_loss"]
    assert history[-1]["val_loss"] < history[0]["val_loss"]
    policy = load_policy(tmp_path / "run")
    assert policy.kind == model and policy.meta["epoch"] == summary["best"]["epoch"]
    obs, _ = recent_inputs(
        np.zeros((1, 6)) + [300, 300, 3.1, 0, 0, 0], [], carry_episode(0).scenario
    )
    assert policy.sample(obs, None, np.random.default_rng(0)).shape == (HORIZON, 4)


class _Interrupted(Exception):
    pass


def test_resume_after_an_interrupted_run_reproduces_the_uninterrupted_one(dataset, tmp_path):
    config = tiny("diffusion-h", epochs=3, dropout=0.1)
    train_policy(dataset, tmp_path / "full", config, progress=False, log=str)

    def stop_after_first_epoch(line: str) -> None:
        if line.startswith("epoch   1"):
            raise _Interrupted

    with pytest.raises(_Interrupted):
        train_policy(dataset, tmp_path / "cut", config, progress=False, log=stop_after_first_epoch)
    torch.manual_seed(123)  # the process goes on with other random state: resume restores it
    train_policy(dataset, tmp_path / "cut", resume=True, progress=False, log=str)

    def curve(run):
        history = json.loads((tmp_path / run / "history.json").read_text())
        return [{k: v for k, v in r.items() if k != "wall_s"} for r in history]

    assert curve("cut") == curve("full")
    (full_best, cut_best), (full_last, cut_last) = (
        [read_checkpoint(tmp_path / run / name) for run in ("full", "cut")]
        for name in ("best.pt", "last.pt")
    )
    for a, b in (
        (full_best["state_dict"], cut_best["state_dict"]),
        (full_last["weights"], cut_last["weights"]),
        (full_last["model"]["state_dict"], cut_last["model"]["state_dict"]),
    ):
        assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def test_resume_refuses_another_config_and_a_fresh_run_refuses_an_old_dir(dataset, tmp_path):
    train_policy(dataset, tmp_path / "run", tiny("bc", epochs=1), progress=False, log=str)
    with pytest.raises(FileExistsError, match="--resume"):
        train_policy(dataset, tmp_path / "run", tiny("bc", epochs=1), progress=False, log=str)
    with pytest.raises(ValueError, match=r"lr=0\.5 \(run has 0\.003\)"):
        train_policy(
            dataset, tmp_path / "run", resume=True, overrides={"lr": 0.5}, progress=False, log=str
        )


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("lr: -1\n", "'lr' must be a number"),
        ("layer: 2\n", r"unknown key\(s\) \['layer'\]"),
        ("batch_size: many\n", "'batch_size' must be a positive integer"),
        ("heads: 3\n", "multiple of 'heads'"),
        ("model: bc\n", "'model' is 'bc' but --model is 'diffusion'"),
    ],
)
def test_bad_config_fields_are_named(tmp_path, text, message):
    path = tmp_path / "bad.yaml"
    path.write_text(text)
    with pytest.raises(ValueError, match=message):
        load_policy_config(path, "diffusion")


def test_presets_and_model_defaults():
    assert load_policy_config("fast", "bc").model == "bc"
    assert default_config("bc").lr != default_config("diffusion").lr
    assert PolicyConfig.from_dict(default_config("bc").to_dict()) == default_config("bc")


def test_train_command_line_trains_prints_configs_and_rejects_bad_input(dataset, tmp_path, capsys):
    assert main(["train", "--model", "diffusion", "--print-config"]) == 0
    printed = yaml.safe_load(capsys.readouterr().out)
    assert PolicyConfig.from_dict(printed) == default_config("diffusion")
    config = tmp_path / "tiny.yaml"
    config.write_text(yaml.safe_dump({**TINY, "epochs": 1}))
    run = tmp_path / "run"
    args = ["train", "--model", "bc", "--data", str(dataset), "--out", str(run), "--quiet"]
    assert main([*args, "--config", str(config), "--threads", "1"]) == 0
    assert load_policy(run).kind == "bc"
    capsys.readouterr()
    resume = ["train", "--model", "diffusion", "--data", str(dataset), "--out", str(run)]
    assert main([*resume, "--resume", "--quiet"]) == 2
    assert "model='diffusion' (run has 'bc')" in capsys.readouterr().err
    config.write_text("epochs: 0\n")
    assert main([*args[:-3], "--out", str(tmp_path / "other"), "--config", str(config)]) == 2
    assert "'epochs' must be a positive integer" in capsys.readouterr().err
