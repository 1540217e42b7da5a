"""VRNN training throughput: milliseconds of one optimiser step per training window.

What issue #4's "plateau within 10 minutes on 2 cores" depends on. Each row times the whole
step (forward over the T = 120 window, backward, gradient clipping, Adam) of the default
architecture on synthetic windows (the cost does not depend on the values):

- ``bs64_1thread``: batch 64 on one thread;
- ``bs64_shards2``: batch 64 in two shards on two threads (the default ``shards: 2``, see
  :func:`cocarry.models.training.batch_gradient`): what ``cocarry train`` runs;
- ``bs128_torch2``: batch 128, one shard, torch's two intra-op threads;
- ``bs128_shards2``, ``bs256_shards2``: larger batches in two shards;
- ``bs64_shards2_rollout``: as ``bs64_shards2`` with the free-running error weighted
  (``rollout_weight`` > 0: the preset ``rollout``), whose 90-step rollouts autograd
  differentiates;
- ``bs64_shards2_energy``: the same with the energy score of two rollouts per window
  (``rollout_score: energy``: the preset ``energy``).

``ms_per_window`` is the median step time over the batch size; ``epoch_s_default_data`` what
that makes one epoch of the default dataset's 4250 training windows (validation not counted).
The machine may be shared: repeat, look at the medians.

Measured on this project's 2-core machine with the numba recurrence
(:mod:`cocarry.models.bptt`), against autograd through the same loop before it:
bs64_1thread 3.5 ms per window (7.1 before), bs64_shards2 1.9 (6.6), bs128_shards2 1.8 (4.2).
With the free-running error (2026-12-24, same machine, one run): bs64_shards2 0.66 ms per
window, bs64_shards2_rollout 3.05 (the preset ``rollout``'s 8 epochs took 2 min 20 s). With the
energy score (later that day, one run of ``--repeats 4``, the machine slower: bs64_shards2 1.04
ms): bs64_shards2_rollout 6.67, bs64_shards2_energy 9.83 ms per window, 1.5 times the squared
error's cost (the preset ``energy``'s 4 epochs took 3 min 11 s to 4 min 16 s).
Targets: bs64_shards2 at most 2.5 ms per window (an epoch of the default dataset in about
10 s, so that the ``fast`` preset's 56 epochs fit in 10 minutes with validation).

    python benchmarks/bench_training.py [--json] [--repeats N]
"""

from __future__ import annotations

import argparse
import json
import time
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import numpy as np
import torch

from cocarry.models.training import Batch, batch_gradient
from cocarry.models.training_config import TrainConfig
from cocarry.models.vrnn import VRNN

DEFAULT_TRAIN_WINDOWS = 4250
VARIANTS = {  # name: (batch size, shards, torch intra-op threads, free-running score or None)
    "bs64_1thread": (64, 1, 1, None),
    "bs64_shards2": (64, 2, 1, None),
    "bs128_torch2": (128, 1, 2, None),
    "bs128_shards2": (128, 2, 1, None),
    "bs256_shards2": (256, 2, 1, None),
    "bs64_shards2_rollout": (64, 2, 1, "squared"),
    "bs64_shards2_energy": (64, 2, 1, "energy"),
}


def rollout_inputs(batch: int, config: TrainConfig) -> dict[str, torch.Tensor]:
    """Poses of a straight carry at 1 px per frame and a scene of three obstacles per window
    (the rollout's cost does not depend on them either)."""
    steps = torch.arange(config.model.length + 1, dtype=torch.float32)
    poses = torch.stack(
        [240 + steps, torch.full_like(steps, 300.0), torch.full_like(steps, 3.14)], -1
    )
    obstacles = torch.tensor([[600.0, 300.0], [400.0, 200.0], [800.0, 420.0]])
    return {
        "poses": poses.expand(batch, -1, -1).contiguous(),
        "goal": torch.tensor([960.0, 300.0]).expand(batch, -1).contiguous(),
        "obstacles": obstacles.expand(batch, -1, -1).contiguous(),
    }


def time_steps(
    batch: int, shards: int, threads: int, rollout: str | None, repeats: int
) -> dict[str, Any]:
    torch.set_num_threads(threads)
    torch.manual_seed(0)
    config = TrainConfig(
        recon_weight=40.0,
        batch_size=batch,
        shards=shards,
        rollout_weight=float(rollout is not None),
        rollout_score=rollout or "squared",
    )
    net = VRNN(config.model)
    params = list(net.parameters())
    opt = torch.optim.Adam(params, lr=1e-3)
    gen = torch.Generator().manual_seed(0)
    x = torch.randn((batch, config.model.length, config.model.x_dim), generator=gen)
    mask = torch.ones((batch, config.model.length))
    times = []
    with ThreadPoolExecutor(shards) as pool:
        for i in range(repeats + 1):  # the first step warms up
            noise = torch.randn((batch, config.model.length, config.model.z_dim), generator=gen)
            b = Batch(x, mask, noise)
            if rollout is not None:
                free = (batch, config.model.length - config.model.history, config.model.z_dim)
                b = Batch(
                    x,
                    mask,
                    noise,
                    torch.randn(free, generator=gen),
                    torch.randn(free, generator=gen) if rollout == "energy" else None,
                    **rollout_inputs(batch, config),
                )
            t0 = time.perf_counter()
            _, _, _, grads = batch_gradient(net, params, b, config, 1.0, pool)
            for p, g in zip(params, grads, strict=True):
                p.grad = g
            torch.nn.utils.clip_grad_norm_(params, 1.0)
            opt.step()
            if i:
                times.append(time.perf_counter() - t0)
    step_ms = float(np.median(times) * 1e3)
    return {
        "batch": batch,
        "shards": shards,
        "torch_threads": threads,
        "rollout": rollout,
        "step_ms": step_ms,
        "ms_per_window": step_ms / batch,
        "epoch_s_default_data": step_ms / batch * DEFAULT_TRAIN_WINDOWS / 1e3,
        "repeats": repeats,
    }


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--json", action="store_true", help="print JSON only")
    parser.add_argument("--repeats", type=int, default=8, help="timed steps per variant")
    args = parser.parse_args()
    rows = {name: time_steps(*spec, args.repeats) for name, spec in VARIANTS.items()}
    base = rows["bs64_1thread"]["ms_per_window"]
    for row in rows.values():
        row["speedup"] = base / row["ms_per_window"]
    if args.json:
        print(json.dumps(rows, indent=2))
        return
    print(f"{'variant':22s} {'step ms':>8s} {'ms/window':>10s} {'epoch s':>8s} {'speed-up':>9s}")
    for name, row in rows.items():
        print(
            f"{name:22s} {row['step_ms']:8.0f} {row['ms_per_window']:10.2f} "
            f"{row['epoch_s_default_data']:8.1f} {row['speedup']:8.2f}x"
        )


if __name__ == "__main__":
    main()
