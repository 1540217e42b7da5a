"""Training: windows, configuration, the loss going down, determinism, exact resumption
after a kill, and the train / eval command lines."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

from _motion_helpers import carry_episode, write_dataset
from cocarry.models import features as feat
from cocarry.models.checkpoint import load_model, read_checkpoint
from cocarry.models.training import Batch, batch_gradient, beta_at, train
from cocarry.models.training_config import TrainConfig, config_yaml, load_config, presets
from cocarry.models.vrnn import VRNN, VRNNConfig
from cocarry.models.windows import cut_windows, fit_normalization, window_starts
from cocarry.ui.cli import main

ROOT = Path(__file__).resolve().parents[1]
TINY = {
    "model": {"embed_hidden": 16, "coder_hidden": 32, "rnn_hidden": 16, "history": 5, "length": 20},
    "stride": 15,
    "min_steps": 6,
    "batch_size": 16,
    "epochs": 4,
    "val_windows": 6,
    "val_samples": 4,
    "figure_every": 2,
    "log_every": 2,
}


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    return write_dataset(tmp_path_factory.mktemp("data"), n_train=6, n_val=2, n_steps=90)


def tiny_config(**changes) -> TrainConfig:
    return TrainConfig.from_dict({**TINY, **changes})


# ----------------------------------------------------------------------------- windows


def test_window_starts_cover_the_episode_end():
    # 101 poses, windows of 30 frames every 25: 0, 25, 50 and one aligned with the end (70)
    assert window_starts(101, 30, 25) == [0, 25, 50, 70]
    assert window_starts(101, 30, 35) == [0, 35, 70]
    assert window_starts(20, 30, 5) == []


def test_cut_windows_pads_short_episodes_and_drops_tiny_ones():
    long_ep, short_ep, tiny_ep = carry_episode(0, 60), carry_episode(1, 12), carry_episode(2, 3)
    w = cut_windows([long_ep, short_ep, tiny_ep], length=20, stride=25, min_steps=5)
    assert w.x.shape == (4, 20, 8) and w.dropped == 1 and w.padded == 1
    assert w.episode.tolist() == [0, 0, 0, 1] and w.start.tolist() == [0, 25, 40, 0]
    assert w.mask[:3].all() and w.mask[3].sum() == 12 and (w.x[3, 12:] == 0).all()
    assert w.x[1] == pytest.approx(
        feat.step_features(long_ep.poses[25:46], long_ep.scenario).astype(np.float32)
    )


def test_cut_windows_with_frame_skip_uses_every_kth_pose():
    ep = carry_episode(0, 60)
    w = cut_windows([ep], length=10, frame_skip=3, stride=4)
    assert w.start.tolist() == [0, 4, 8, 12, 16, 20, 24, 28, 30]  # 30 = aligned with the end
    assert w.x[1] == pytest.approx(
        feat.step_features(ep.poses[4:35:3], ep.scenario).astype(np.float32)
    )


def test_normalization_of_residual_and_absolute_targets():
    w = cut_windows([carry_episode(i, 80) for i in range(3)], length=20, stride=10)
    res, absolute = fit_normalization(w, residual=True), fit_normalization(w, residual=False)
    assert res["x_std"].shape == (8,) and (res["x_std"] > 0).all()
    assert absolute["y_std"] == pytest.approx(res["x_std"][:4])  # the changes themselves
    changes = w.x[..., :4].astype(np.float64)
    assert res["y_std"] == pytest.approx(np.diff(changes, axis=1).reshape(-1, 4).std(0), rel=1e-6)
    assert (res["y_std"] < 0.2 * absolute["y_std"]).all()  # smooth motion: changes change little


# ----------------------------------------------------------------------------- configuration


def test_config_yaml_documents_and_round_trips_the_defaults(tmp_path):
    text = config_yaml()
    assert "lr: 0.0008  # Adam learning rate" in text and "  z_dim: 6  #" in text
    (tmp_path / "c.yaml").write_text(text)
    assert load_config(tmp_path / "c.yaml") == TrainConfig()
    (tmp_path / "partial.yaml").write_text("epochs: 7\nlr: 1e-3\nmodel:\n  history: 10\n")
    cfg = load_config(tmp_path / "partial.yaml")
    assert (cfg.epochs, cfg.lr, cfg.model.history, cfg.model.length) == (7, 1e-3, 10, 120)
    assert cfg.with_overrides(epochs=3, seed=None).epochs == 3


def test_packaged_preset_loads_by_name_and_a_missing_file_names_the_presets(tmp_path, monkeypatch):
    assert "fast" in presets()
    fast = load_config("fast")
    assert (fast.lr, fast.lr_schedule, fast.epochs, fast.beta_cycles, fast.recon_weight) == (
        4e-3,
        "cosine",
        56,
        2,
        40.0,
    )
    assert fast.model == TrainConfig().model and fast.batch_size == TrainConfig().batch_size
    monkeypatch.chdir(tmp_path)
    (tmp_path / "fast").write_text("epochs: 3\n")  # a file of that name wins over the preset
    assert load_config("fast").epochs == 3
    with pytest.raises(
        ValueError, match="nope.yaml: cannot read config .*packaged presets: .*fast"
    ):
        load_config(tmp_path / "nope.yaml")


@pytest.mark.parametrize(
    "text, message",
    [
        ("epochz: 3\n", "unknown key"),
        ("lr: -1\n", "'lr' must be a number"),
        ("model:\n  history: 200\n", "history .* must be shorter"),
        ("model:\n  x_dim: 12\n", "x_dim/y_dim must be 8/4"),
        ("model:\n  residual: 1\n", "'residual' must be true or false"),
        ("lr_schedule: step\n", "'lr_schedule' must be 'plateau' or 'cosine'"),
        ("lr_floor: 0\n", "'lr_floor' must be a number in \\(0, 1\\]"),
        ("rollout_weight: -1\n", "'rollout_weight' must be a number in \\[0, inf\\)"),
        ("rollout_score: cubed\n", "'rollout_score' must be one of \\('squared', 'energy'\\)"),
        ("init: 3\n", "'init' must be a checkpoint path or name"),
    ],
)
def test_bad_config_is_rejected_with_its_field(tmp_path, text, message):
    (tmp_path / "bad.yaml").write_text(text)
    with pytest.raises(ValueError, match=message):
        load_config(tmp_path / "bad.yaml")


def test_beta_schedule_is_cyclic_linear():
    total, cycles = 400, 4  # cycles of 100 steps, ramp over the first 50
    values = [beta_at(s, total, cycles, 0.5) for s in (0, 25, 50, 99, 100, 125, 399)]
    assert values == pytest.approx([0.0, 0.5, 1.0, 1.0, 0.0, 0.5, 1.0])


# ----------------------------------------------------------------------------- learning


def _elbo_loss(net: VRNN, w, gen: torch.Generator) -> torch.Tensor:
    x, mask = torch.from_numpy(w.x), torch.from_numpy(w.mask)
    recon, kl = net.elbo_terms(x, mask, torch.randn((len(x), 20, 6), generator=gen))
    return (recon.sum() + 0.1 * kl.sum()) / mask.sum()


def _free_running_loss(net: VRNN, w, gen: torch.Generator) -> torch.Tensor:
    args = [torch.from_numpy(a) for a in (w.x, w.poses, w.goal, w.obstacles, w.mask)]
    return net.rollout_terms(*args, torch.randn((len(w), 15, 6), generator=gen)).mean()


def _energy_loss(net: VRNN, w, gen: torch.Generator) -> torch.Tensor:
    args = [torch.from_numpy(a) for a in (w.x, w.poses, w.goal, w.obstacles, w.mask)]
    draws = [torch.randn((len(w), 15, 6), generator=gen) for _ in range(2)]
    return net.rollout_terms(*args, *draws).mean()


@pytest.mark.parametrize(
    "loss_of",
    [_elbo_loss, _free_running_loss, _energy_loss],
    ids=["elbo", "rollout", "rollout-energy"],
)
def test_loss_decreases_on_a_tiny_dataset(loss_of):
    w = cut_windows([carry_episode(i, 60) for i in range(4)], length=20, stride=10)
    torch.manual_seed(0)
    net = VRNN(VRNNConfig(embed_hidden=16, coder_hidden=32, rnn_hidden=16, history=5, length=20))
    net.set_normalization(**fit_normalization(w))
    opt = torch.optim.Adam(net.parameters(), lr=3e-3)
    gen = torch.Generator().manual_seed(0)
    losses = []
    for _ in range(40):
        loss = loss_of(net, w, gen)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    assert np.mean(losses[-5:]) < 0.75 * np.mean(losses[:5])


@pytest.mark.parametrize("shards", [1, 3])
def test_batch_gradient_on_shards_is_the_whole_batch_gradient(shards):
    w = cut_windows([carry_episode(i, 60) for i in range(4)], length=20, stride=10)  # 13 windows
    torch.manual_seed(0)
    net = VRNN(VRNNConfig(embed_hidden=16, coder_hidden=32, rnn_hidden=16, history=5, length=20))
    net.set_normalization(**fit_normalization(w))
    params = list(net.parameters())
    x, mask = torch.from_numpy(w.x), torch.from_numpy(w.mask)
    mask[-1, 12:] = 0.0  # a padded window: its loss is per real step of the whole batch
    noise = torch.randn((len(x), 20, 6), generator=torch.Generator().manual_seed(0))
    recon, kl = net.elbo_terms(x, mask, noise)
    ((10.0 * recon.sum() + 0.3 * kl.sum()) / mask.sum()).backward()
    config = TrainConfig(model=net.config, recon_weight=10.0, shards=shards)
    with ThreadPoolExecutor(shards) as pool:
        r, k, e, grads = batch_gradient(net, params, Batch(x, mask, noise), config, 0.3, pool)
    assert e == 0.0
    recon, kl = recon.detach(), kl.detach()
    assert (r, k) == (
        pytest.approx(float(recon.sum()), rel=1e-5),
        pytest.approx(float(kl.sum()), rel=1e-5),
    )
    for p, g in zip(params, grads, strict=True):
        assert torch.allclose(g, p.grad, rtol=1e-4, atol=1e-6)


def test_an_energy_batch_draws_a_second_run_and_its_shards_carry_it():
    w = cut_windows([carry_episode(i, 60) for i in range(4)], length=20, stride=10)
    torch.manual_seed(0)
    net = VRNN(VRNNConfig(embed_hidden=16, coder_hidden=32, rnn_hidden=16, history=5, length=20))
    net.set_normalization(**fit_normalization(w))
    idx = np.arange(len(w))
    gen = torch.Generator().manual_seed(0)
    energy = TrainConfig(model=net.config, rollout_weight=1.0, rollout_score="energy")
    squared = TrainConfig(model=net.config, rollout_weight=1.0)
    batch = Batch.draw(w, idx, energy, gen)
    plain = Batch.draw(w, idx, squared, torch.Generator().manual_seed(0))
    assert plain.rollout_noise2 is None and batch.rollout_noise2 is not None
    assert torch.equal(batch.rollout_noise, plain.rollout_noise)  # the first draw is the same
    assert not torch.equal(batch.rollout_noise2, batch.rollout_noise)
    with torch.no_grad():
        whole = batch.rollout_error(net)
        parts = torch.cat([s.rollout_error(net) for s in batch.shards(3)])
        one = plain.rollout_error(net)
    assert torch.allclose(parts, whole, rtol=1e-5)
    full = whole > 0
    assert full.any() and not torch.allclose(whole[full], one[full].sqrt())  # two runs, not one


def test_same_seed_same_run_and_outputs(dataset, tmp_path):
    runs = [
        train(
            dataset,
            tmp_path / name,
            tiny_config(epochs=2, seed=seed),
            progress=False,
            log=lambda s: None,
        )
        for name, seed in (("a", 0), ("b", 0), ("c", 1))
    ]
    hist = [json.loads((tmp_path / name / "history.json").read_text()) for name in "abc"]
    keys = ("train_loss", "val_loss", "val_ade_px")
    assert [[h[k] for k in keys] for h in hist[0]] == [[h[k] for k in keys] for h in hist[1]]
    assert hist[0][-1]["val_loss"] != hist[2][-1]["val_loss"]
    assert runs[0]["best"] == runs[1]["best"]
    sd_a, sd_b = (read_checkpoint(tmp_path / name / "best.pt")["state_dict"] for name in "ab")
    assert all(torch.equal(sd_a[k], sd_b[k]) for k in sd_a)
    for name in "abc":  # the run directory holds the documented files
        assert {p.name for p in (tmp_path / name).iterdir()} >= {
            "config.yaml",
            "last.pt",
            "best.pt",
            "history.json",
            "tb",
        }
    model = load_model(tmp_path / "a")
    assert model.config.rnn_hidden == 16 and model.meta["epoch"] >= 1


def test_resume_refuses_other_configs_and_fresh_runs_refuse_old_dirs(dataset, tmp_path):
    train(dataset, tmp_path / "r", tiny_config(epochs=1), progress=False, log=lambda s: None)
    with pytest.raises(FileExistsError, match="--resume"):
        train(dataset, tmp_path / "r", tiny_config(epochs=1), progress=False, log=lambda s: None)
    with pytest.raises(ValueError, match=r"lr=0\.01 \(run has 0\.0008\)"):
        train(dataset, tmp_path / "r", tiny_config(epochs=1, lr=0.01), resume=True, progress=False)
    with pytest.raises(FileNotFoundError, match="nothing to resume"):
        train(dataset, tmp_path / "none", resume=True, progress=False)


def _cli(*args: str) -> list[str]:
    return [
        sys.executable,
        "-c",
        "import sys; from cocarry.ui.cli import main; sys.exit(main(sys.argv[1:]))",
        *args,
    ]


def _env() -> dict[str, str]:
    return {
        **os.environ,
        "PYTHONPATH": str(ROOT / "src") + os.pathsep + os.environ.get("PYTHONPATH", ""),
    }


def test_cosine_schedule_decays_per_batch_to_its_floor(dataset, tmp_path):
    summary = train(
        dataset,
        tmp_path / "c",
        tiny_config(epochs=3, lr=1e-2, lr_schedule="cosine", lr_floor=0.1),
        progress=False,
        log=lambda s: None,
    )
    history = json.loads((tmp_path / "c" / "history.json").read_text())
    steps = [r["step"] for r in history]  # batches done after each epoch
    total = steps[-1]
    expected = [1e-3 + 0.5 * (1e-2 - 1e-3) * (1 + np.cos(np.pi * s / total)) for s in steps]
    assert [r["lr"] for r in history] == pytest.approx(expected)
    assert history[-1]["lr"] == pytest.approx(1e-3) and summary["epochs"] == 3


@pytest.mark.parametrize(
    "changes",
    [{"lr_schedule": "plateau"}, {"lr_schedule": "cosine"}, {"rollout_weight": 1.0}],
    ids=["plateau", "cosine", "rollout"],
)
def test_resume_after_kill_reproduces_the_uninterrupted_run(dataset, tmp_path, changes):
    config = tmp_path / "tiny.yaml"
    config.write_text(yaml.safe_dump({**TINY, "epochs": 5, "figure_every": 0, **changes}))
    base = ["train", "--data", str(dataset), "--config", str(config), "--quiet"]
    subprocess.run(
        _cli(*base, "--out", str(tmp_path / "full")), check=True, env=_env(), capture_output=True
    )
    proc = subprocess.Popen(
        _cli(*base, "--out", str(tmp_path / "killed")),
        env=_env(),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    history = tmp_path / "killed" / "history.json"
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and proc.poll() is None:
        if history.exists() and len(json.loads(history.read_text())) >= 2:
            break
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    done_before = len(json.loads(history.read_text()))
    assert done_before < 5, "the run finished before it could be killed"
    subprocess.run(
        _cli(
            "train",
            "--data",
            str(dataset),
            "--out",
            str(tmp_path / "killed"),
            "--resume",
            "--quiet",
        ),
        check=True,
        env=_env(),
        capture_output=True,
    )
    full = json.loads((tmp_path / "full" / "history.json").read_text())
    resumed = json.loads(history.read_text())
    keys = ("epoch", "step", "train_loss", "train_kl", "val_loss", "val_ade_px", "beta", "lr")
    if "rollout_weight" in changes:
        keys += ("train_rollout", "val_rollout")
    assert [[r[k] for k in keys] for r in resumed] == [[r[k] for k in keys] for r in full]


def test_fine_tuning_starts_from_the_checkpoint_it_names(dataset, tmp_path):
    train(dataset, tmp_path / "base", tiny_config(epochs=2), progress=False, log=lambda s: None)
    base = tmp_path / "base" / "best.pt"
    # with a vanishing learning rate the weights and standardisation stay the checkpoint's
    still = tiny_config(init=str(base), epochs=1, lr=1e-12, rollout_weight=1.0)
    train(dataset, tmp_path / "still", still, progress=False, log=lambda s: None)
    sd_base, sd_still = (
        read_checkpoint(p)["state_dict"] for p in (base, tmp_path / "still" / "best.pt")
    )
    assert all(torch.allclose(sd_base[k], sd_still[k], atol=1e-6) for k in sd_base)
    (record,) = json.loads((tmp_path / "still" / "history.json").read_text())
    assert record["val_rollout"] > 0 and record["train_rollout"] > 0
    assert record["val_loss"] > record["val_recon"] + record["val_kl"]  # the error counts
    with pytest.raises(ValueError, match="rnn_hidden"):
        other = {**TINY["model"], "rnn_hidden": 8}
        train(dataset, tmp_path / "x", tiny_config(init=str(base), model=other), progress=False)
    with pytest.raises(ValueError, match="config .init.: .*no such checkpoint file"):
        train(dataset, tmp_path / "y", tiny_config(init=str(tmp_path / "nope.pt")), progress=False)


def test_train_and_eval_plans_command_lines(dataset, tmp_path, capsys):
    config = tmp_path / "tiny.yaml"
    config.write_text(yaml.safe_dump({**TINY, "epochs": 1}))
    run = tmp_path / "run"
    assert (
        main(
            ["train", "--data", str(dataset), "--out", str(run), "--config", str(config), "--quiet"]
        )
        == 0
    )
    assert "done: 1 epochs" in capsys.readouterr().out
    out = tmp_path / "eval" / "plans.json"
    assert (
        main(
            [
                "eval",
                "plans",
                "--data",
                str(dataset),
                "--split",
                "test_holdout",
                "--model",
                str(run),
                "--json",
                str(out),
                "--samples",
                "4",
                "--horizon",
                "15",
                "--every",
                "20",
            ]
        )
        == 0
    )
    result = json.loads(out.read_text())
    assert set(result["sources"]) == {"vrnn", "rrt"}  # RRT beside the VRNN, same protocol
    for name, s in result["sources"].items():
        assert s["starts"] >= 2 and s["n_samples"] == 4, name
        assert set(s["fd_1e3_per_dim"]) == {"x", "y", "theta"} and s["l2"] > 0
    assert result["sources"]["vrnn"]["starts"] == result["sources"]["rrt"]["starts"]
    assert Path(result["figure"]).is_file()
    assert (
        main(["eval", "plans", "--data", str(dataset), "--split", "unseen_map", "--json", str(out)])
        == 2
    )
    assert "no episodes" in capsys.readouterr().err


def test_print_config_shows_the_run_a_preset_and_overrides_make(capsys):
    assert main(["train", "--config", "rollout", "--epochs", "4", "--print-config"]) == 0
    shown = yaml.safe_load(capsys.readouterr().out)
    want = load_config("rollout").with_overrides(epochs=4)
    assert TrainConfig.from_dict(shown) == want and shown["init"] == "default"
    assert main(["train", "--print-config"]) == 0
    assert TrainConfig.from_dict(yaml.safe_load(capsys.readouterr().out)) == TrainConfig()
