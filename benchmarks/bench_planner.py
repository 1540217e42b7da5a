"""Planner speed. Each section measures one planner; ``--only NAME`` runs one section.

rrt: OMPL RRT (cocarry.planners.ompl_search, default settings) on the 63 training configurations
from their start poses: time to the first solution within 1 s (median / p90 / max of the solved
searches, and how many solved), the share solved within one 30 Hz frame (the partners' per-frame
replan budget) and how far such frame-budgeted calls overran, and the validity checker's
throughput: checks per second during the searches (OMPL calling back into Python, RRT's own
work included) and the bare callback rate (``SpaceInformation.isValid`` on random poses).

vrnn: the VRNN receding-horizon planner (cocarry.planners.vrnn_planner, 64 candidates over 3 s)
at the model's frame skip 1 (the shipped checkpoint) and 3 (an untrained model of that frame
skip: the cost does not depend on the weights), and the paper authors' model (``paper``, frame
skip 5: 18 model steps for the 3 s). ``cycle``: one full planning cycle per frame
(``act`` with ``plan_every=1`` and no real-time guard: observe, rollout, scoring, control),
median and p99, with the rollout and scoring parts timed alone. ``act``: the ``vrnn`` partner as
it plays (defaults: planning on its worker thread, a request every third frame), frames paced at
30 Hz, p99 over every frame while the worker plans, with the plans per second it delivered.
Targets on a quiet 2-core machine: cycle median <= 20 ms and p99 <= 25 ms at skip 1, median
<= 10 ms at skip 3, ``act`` p99 <= 2 ms in every configuration. The
machine may be shared: compare versions in one run, interleaved, over many repetitions.

copolicy: the joint co-policies as planners (cocarry.planners.copolicy), the shipped
checkpoints (an untrained policy of the default size where one is missing: the cost does not
depend on the weights; ``checkpoint`` says which). ``plan``: one planning cycle (inputs from
the history, one sample, checks), p50 and p99 over ``--frames / 3`` cycles of a table sliding
1 px per frame, for the diffusion policy at 1, 2, 4, 8 and 16 denoising steps, each cold
(from noise) and warm-started (from the shifted previous plan: half the steps run), for
``diffusion-h`` at its default steps and for BC. ``act``: the ``diffusion`` partner as it
plays (planning on its worker thread), frames paced at 30 Hz, with the plans per second it
delivered. Budget: one plan in at most 25 ms (p99) at 10 plans per second on 2 cores, and
``act`` p99 <= 2 ms.

    python benchmarks/bench_planner.py [--json] [--only rrt|vrnn|copolicy] [--frames N]
"""

from __future__ import annotations

import argparse
import json
import os
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from cocarry.planners.ompl_search import FRAME_BUDGET, RRTPlanner
from cocarry.sim.maps import get_map_set


def _stats(values: list[float]) -> dict[str, float | None]:
    if not values:
        return {"median": None, "p90": None, "max": None}
    v = np.asarray(values)
    return {
        "median": float(np.median(v)),
        "p90": float(np.percentile(v, 90)),
        "max": float(v.max()),
    }


def bench_rrt(args: argparse.Namespace) -> dict:
    scenarios = get_map_set("train").enumerate()
    planners = [RRTPlanner(sc) for sc in scenarios]
    planners[0].plan(scenarios[0].table_init, seed=0, time_limit=0.2)  # warm-up: compiled kernels
    solved, checks, seconds = [], 0, 0.0
    for i, (sc, planner) in enumerate(zip(scenarios, planners, strict=True)):
        plan = planner.plan(sc.table_init, seed=args.seed + i, time_limit=1.0)
        checks, seconds = checks + plan.checks, seconds + plan.seconds
        if plan.exact:
            solved.append(plan.seconds)
    frame_hits, overrun = 0, []
    for i, (sc, planner) in enumerate(zip(scenarios, planners, strict=True)):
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


def _ms(values: list[float]) -> dict[str, float]:
    v = np.asarray(values) * 1e3
    return {
        "median_ms": float(np.median(v)),
        "p99_ms": float(np.percentile(v, 99)),
        "max_ms": float(v.max()),
    }


def _drive(planner, scenario, frames: int, paced: bool = False) -> list[float]:
    """Wall time of ``act`` on each of ``frames`` frames of a table sliding 1 px per frame;
    ``paced``: one frame per 1/30 s of wall time (a real-time planner plans in between)."""
    from cocarry.partners.protocol import observation

    planner.reset(scenario.to_dict())
    times, last = [], np.zeros(2)
    x0, y0, th = scenario.table_init
    begin = time.perf_counter()
    for step in range(frames):
        if paced:
            time.sleep(max(0.0, begin + step / 30 - time.perf_counter()))
        state = np.array([x0 + step, y0, th, 30.0, 0.0, 0.0])
        start = time.perf_counter()
        last = planner.act(observation(step / 30, step, state, last))
        times.append(time.perf_counter() - start)
    return times


def bench_vrnn(args: argparse.Namespace) -> dict:
    import torch

    from cocarry.models.checkpoint import load_model
    from cocarry.models.motion import MotionModel
    from cocarry.models.vrnn import VRNN, VRNNConfig
    from cocarry.planners.scoring import score_candidates
    from cocarry.planners.vrnn_planner import PlannerConfig, VRNNPlanner
    from cocarry.sim import geometry

    scenario = get_map_set("train")[10]
    torch.manual_seed(args.seed)
    models = {
        1: load_model(),
        3: MotionModel(VRNN(VRNNConfig(frame_skip=3))),
        5: load_model("paper"),
    }
    out: dict[str, dict] = {}
    for skip, model in models.items():
        rng = np.random.default_rng(args.seed)
        cycle = VRNNPlanner("robot", rng, PlannerConfig(realtime=False, plan_every=1), model=model)
        _drive(cycle, scenario, 60)  # warm-up: compiled kernels, full history
        times = _drive(cycle, scenario, args.frames)
        state = cycle._state
        c = cycle.config
        rollout, scoring = [], []
        packed = geometry.as_packed(scenario)
        score_candidates(
            state.rollout(c.n_candidates, cycle.horizon, rng=rng),
            packed,
            c.collision_penalty,
            c.goal_bonus,
        )
        for _ in range(args.frames):
            noise = model.noise(c.n_candidates, cycle.horizon, rng, correlation=c.noise_correlation)
            start = time.perf_counter()
            futures = state.rollout(c.n_candidates, cycle.horizon, noise=noise)
            mid = time.perf_counter()
            score_candidates(futures, packed, c.collision_penalty, c.goal_bonus)
            rollout.append(mid - start)
            scoring.append(time.perf_counter() - mid)
        live = VRNNPlanner("robot", np.random.default_rng(args.seed), PlannerConfig(), model=model)
        acts = _drive(live, scenario, args.frames, paced=True)
        stats = live.planning_stats()
        live.close()
        out[f"skip{skip}"] = {
            "horizon_steps": cycle.horizon,
            "candidates": c.n_candidates,
            "cycle": _ms(times),
            "rollout": _ms(rollout),
            "scoring": _ms(scoring),
            "act_vrnn_partner": {
                **_ms(acts),
                "plans_per_s": stats["plans_per_s"],
                "background_cycle_p50_ms": stats["cycle_ms_p50"],
                "plan_age_p99_ms": stats["plan_age_ms_p99"],
                "target_p99_ms": 2.0,
            },
            "target_cycle_median_ms": 20.0 if skip == 1 else 10.0,
            "target_cycle_p99_ms": 25.0 if skip == 1 else None,
            "meets_targets": bool(
                np.median(times) * 1e3 <= (20.0 if skip == 1 else 10.0)
                and (skip != 1 or np.percentile(times, 99) * 1e3 <= 25.0)
                and np.percentile(acts, 99) * 1e3 <= 2.0
            ),
        }
    return out


def _policy(kind: str):
    """The shipped co-policy of ``kind`` and its file, or an untrained one of the default size
    and "untrained" when the checkpoint is missing."""
    import torch

    from cocarry.models.checkpoint import CheckpointError
    from cocarry.models.copolicy import ACTION_DIM, OBS_DIM, load_policy
    from cocarry.models.policy_config import PolicyConfig

    try:
        policy = load_policy(kind)
        return policy, str(policy.meta.get("checkpoint"))
    except CheckpointError:
        pass
    torch.manual_seed(0)
    config = PolicyConfig(model=kind)
    norm = {
        "obs_mean": np.zeros(OBS_DIM, np.float32),
        "obs_std": np.ones(OBS_DIM, np.float32),
        "act_min": -np.ones(ACTION_DIM, np.float32),
        "act_max": np.ones(ACTION_DIM, np.float32),
    }
    if kind == "bc":
        from cocarry.models.bc import BCPolicy, make_net

        return BCPolicy(make_net(config), config, norm), "untrained"
    from cocarry.models.diffusion import DiffusionPolicy
    from cocarry.models.diffusion import make_net as make_denoiser

    return DiffusionPolicy(make_denoiser(config), config, norm), "untrained"


def bench_copolicy(args: argparse.Namespace) -> dict:
    import torch

    from cocarry.models.copolicy import FRAME_STEP
    from cocarry.planners.copolicy import CoPolicyConfig, CoPolicyPlanner

    scenario = get_map_set("train")[10]
    budget_ms = 25.0

    def plan_times(kind: str, policy, **options) -> list[float]:
        """Wall time of each planning cycle of an offline planner driven along a slide."""
        config = CoPolicyConfig(kind=kind, realtime=False, **options)
        planner = CoPolicyPlanner("robot", np.random.default_rng(args.seed), config, policy)
        _drive(planner, scenario, 30)  # warm-up: a full history
        _drive(planner, scenario, args.frames)
        return [ms / 1e3 for ms in planner.diagnostics.history_ms]

    policies = {kind: _policy(kind) for kind in ("diffusion", "diffusion-h", "bc")}
    out: dict[str, Any] = {
        "torch_threads": torch.get_num_threads(),
        "checkpoint": {kind: source for kind, (_, source) in policies.items()},
    }
    diffusion = policies["diffusion"][0]
    for steps in (1, 2, 4, 8, 16):
        for warm in (False, True):
            times = plan_times("diffusion", diffusion, steps=steps, warm_start=warm)
            out[f"diffusion.steps{steps}.{'warm' if warm else 'cold'}"] = {
                **_ms(times),
                "within_budget": bool(np.percentile(times, 99) * 1e3 <= budget_ms),
            }
    for kind in ("diffusion-h", "bc"):
        times = plan_times(kind, policies[kind][0])
        out[f"{kind}.default"] = {
            **_ms(times),
            "within_budget": bool(np.percentile(times, 99) * 1e3 <= budget_ms),
        }
    live = CoPolicyPlanner("robot", np.random.default_rng(args.seed), CoPolicyConfig(), diffusion)
    acts = _drive(live, scenario, args.frames, paced=True)
    stats = live.planning_stats()
    live.close()
    out["diffusion.act_partner"] = {
        **_ms(acts),
        "plans_per_s": stats["plans_per_s"],
        "background_cycle_p50_ms": stats["cycle_ms_p50"],
        "background_cycle_p99_ms": stats["cycle_ms_p99"],
        "plan_age_p99_ms": stats["plan_age_ms_p99"],
        "target_plans_per_s": 30 / FRAME_STEP,
        "target_act_p99_ms": 2.0,
    }
    return out


# One entry per planner; a new planner's benchmark is one more function and one more entry.
SECTIONS: dict[str, Callable[[argparse.Namespace], dict]] = {
    "rrt": bench_rrt,
    "vrnn": bench_vrnn,
    "copolicy": bench_copolicy,
}


def _flat(section: dict) -> dict:
    """One level of nesting spelled into the keys (``skip1.cycle``) for the readable print."""
    out = {}
    for key, value in section.items():
        if isinstance(value, dict) and any(isinstance(v, dict) for v in value.values()):
            out.update({f"{key}.{k}": v for k, v in value.items()})
        else:
            out[key] = value
    return out


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--json", action="store_true", help="print JSON only")
    parser.add_argument("--only", choices=sorted(SECTIONS), help="run one section")
    parser.add_argument("--seconds", type=float, default=1.0, help="time per rate measurement")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--frames", type=int, default=300, help="frames timed per VRNN measurement")
    args = parser.parse_args()
    names = [args.only] if args.only else list(SECTIONS)
    results = {name: SECTIONS[name](args) for name in names}
    results["cpus"] = os.cpu_count()
    if args.json:
        print(json.dumps(results, indent=2))
        return
    for name in names:
        print(f"[{name}]")
        for key, value in _flat(results[name]).items():
            if isinstance(value, dict):
                value = ", ".join(
                    f"{k} {v:.4f}" if isinstance(v, float) else f"{k} {'-' if v is None else v}"
                    for k, v in value.items()
                )
            elif isinstance(value, float):
                value = f"{value:,.4f}" if value < 1 else f"{value:,.0f}"
            print(f"  {key:<30} {value}")


if __name__ == "__main__":
    main()
