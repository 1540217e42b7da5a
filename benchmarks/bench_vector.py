"""Throughput of TableCarryVectorEnv.step against the bare BatchSim.advance it wraps.

Usage: ``python benchmarks/bench_vector.py [--num-envs 4096] [--steps 300] [--repeats 5]``.
Reports the median of the repeats (the machine may be shared, so single runs are noisy).
Actions are uniform random joint forces from a fixed seed; tables that finish auto-reset.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

from cocarry.sim.batch import BatchSim
from cocarry.sim.vector import TableCarryVectorEnv


def _rate(fn, n: int, steps: int, repeats: int) -> float:
    fn()  # warm-up (compilation, caches)
    rates = []
    for _ in range(repeats):
        t = time.perf_counter()
        for _ in range(steps):
            fn()
        rates.append(n * steps / (time.perf_counter() - t))
    return statistics.median(rates)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--num-envs", type=int, default=4096)
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--map-set", default="train")
    args = ap.parse_args()
    n = args.num_envs

    env = TableCarryVectorEnv(n, map_set=args.map_set)
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    actions = rng.uniform(-1.0, 1.0, (64, n, 4)).astype(np.float32)
    k = iter(range(10**12))
    finished = [0]

    def env_step() -> None:
        _, _, term, trunc, _ = env.step(actions[next(k) % 64])
        finished[0] += int(term.sum() + trunc.sum())

    sim = BatchSim(env._sim.scenes, n)
    state = np.zeros((n, 6))
    state[:, :3] = env._init_pose[env.scenario_index]
    scene = env.scenario_index

    def sim_step() -> None:  # the same tables, moving, but never reset
        state[:] = sim.advance(state, actions[next(k) % 64], scene).state

    v = _rate(env_step, n, args.steps, args.repeats)
    s = _rate(sim_step, n, args.steps, args.repeats)
    print(f"N={n}: vector env {v / 1e6:.2f} M table-steps/s, bare BatchSim {s / 1e6:.2f} M "
          f"({v / s:.0%}); {finished[0]} episodes ended and auto-reset")


if __name__ == "__main__":
    main()
