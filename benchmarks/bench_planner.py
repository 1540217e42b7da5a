"""Planner speed. Each section measures one planner; ``--only NAME`` runs one section.

rrt: OMPL RRT (cocarry.planners.rrt, default settings) on the 63 training configurations from
their start poses: time to the first solution within 1 s (median / p90 / max of the solved
searches, and how many solved), the share solved within one 30 Hz frame (the partners' per-frame
replan budget) and how far such frame-budgeted calls overran, and the validity checker's
throughput: checks per second during the searches (OMPL calling back into Python, RRT's own
work included) and the bare callback rate (``SpaceInformation.isValid`` on random poses).

    python benchmarks/bench_planner.py [--json] [--only rrt]
"""

from __future__ import annotations

import argparse
import json
import os
import time
from typing import Callable

import numpy as np

from cocarry.planners.rrt import FRAME_BUDGET, RRTPlanner
from cocarry.sim.maps import get_map_set


def _stats(values: list[float]) -> dict[str, float | None]:
    if not values:
        return {"median": None, "p90": None, "max": None}
    v = np.asarray(values)
    return {"median": float(np.median(v)), "p90": float(np.percentile(v, 90)), "max": float(v.max())}


def bench_rrt(args: argparse.Namespace) -> dict:
    scenarios = get_map_set("train").enumerate()
    planners = [RRTPlanner(sc) for sc in scenarios]
    planners[0].plan(scenarios[0].table_init, seed=0, time_limit=0.2)  # warm-up: compiled kernels
    solved, checks, seconds = [], 0, 0.0
    for i, (sc, planner) in enumerate(zip(scenarios, planners)):
        plan = planner.plan(sc.table_init, seed=args.seed + i, time_limit=1.0)
        checks, seconds = checks + plan.checks, seconds + plan.seconds
        if plan.exact:
            solved.append(plan.seconds)
    frame_hits, overrun = 0, []
    for i, (sc, planner) in enumerate(zip(scenarios, planners)):
        plan = planner.plan(sc.table_init, seed=args.seed + 1000 + i, time_limit=FRAME_BUDGET)
        frame_hits += plan.exact
        overrun.append(max(0.0, plan.seconds - FRAME_BUDGET))
    # the bare callback: OMPL's isValid into the Python checker, on poses spread over the window
    planner = planners[-1]
    rng = np.random.default_rng(args.seed)
    states = []
    for x, y, th in rng.uniform([0, 0, -np.pi], [1200, 600, np.pi], (2000, 3)):
        s = planner.space.allocState()
        s.setXY(float(x), float(y))
        s.setYaw(float(th))
        states.append(s)
    n, start = 0, time.perf_counter()
    while time.perf_counter() - start < args.seconds:
        for s in states:
            planner.si.isValid(s)
        n += len(states)
    callback_rate = n / (time.perf_counter() - start)
    return {
        "configurations": len(scenarios),
        "first_solution_s": _stats(solved),
        "solved_within_1s": len(solved),
        "solved_within_one_frame": frame_hits,
        "frame_budget_s": FRAME_BUDGET,
        "frame_budget_overrun_s": _stats(overrun),
        "checks_per_s_during_search": checks / seconds,
        "checker_callbacks_per_s": callback_rate,
    }


# One entry per planner; a new planner's benchmark is one more function and one more entry.
SECTIONS: dict[str, Callable[[argparse.Namespace], dict]] = {
    "rrt": bench_rrt,
}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--json", action="store_true", help="print JSON only")
    parser.add_argument("--only", choices=sorted(SECTIONS), help="run one section")
    parser.add_argument("--seconds", type=float, default=1.0, help="time per rate measurement")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    names = [args.only] if args.only else list(SECTIONS)
    results = {name: SECTIONS[name](args) for name in names}
    results["cpus"] = os.cpu_count()
    if args.json:
        print(json.dumps(results, indent=2))
        return
    for name in names:
        print(f"[{name}]")
        for key, value in results[name].items():
            if isinstance(value, dict):
                value = ", ".join(f"{k} {v:.4f}" if v is not None else f"{k} -" for k, v in value.items())
            elif isinstance(value, float):
                value = f"{value:,.4f}" if value < 1 else f"{value:,.0f}"
            print(f"  {key:<30} {value}")


if __name__ == "__main__":
    main()
