"""The robot stack on its MuJoCo twin: physics speed, the bridge's latency and the sim-to-twin gap.

Three measurements:

1. **Twin speed**: the real-time factor of the physics alone (:class:`TwinPhysics`, both bases
   driving the table along a curve for ``--physics-s`` simulated seconds, nothing else running):
   simulated seconds per wall second. Target: >= 10, so that stepping at 120 Hz in real time
   takes under a tenth of a core.
2. **Command latency** of the bridge over real ROS 1 on loopback (a private roscore): the time
   from a table pose's arrival at the bridge to the publication of the twists computed from it
   (:attr:`cocarry.robot.bridge.Bridge.latencies_s`), p50 and p99 over every tick of the twin
   episodes below. Target: p99 under one 30 Hz tick (33 ms).
3. **Sim-to-twin gap**: each planner (``--planners``, default ``vrnn`` and ``rrt``) with the
   simulated people on the same ``--episodes`` scenarios sampled from the built-in unseen maps
   (``--seed``), once in the 2-D simulator (``cocarry eval teams``'s sweep, real-time clock)
   and once on the twin through the bridge (``cocarry twin``'s episodes, real time): success
   rate, mean completion time of the successful runs, and the outcomes by kind, overall and per
   scenario (on the twin also the bridge's own outcome: a "timeout" there beside the twin's
   "obstacle" is a base that hit an obstacle, which the table's motion capture cannot show).
   The partners' seeds are the same in both (:mod:`cocarry.robot.twin_eval`).

    python benchmarks/bench_robot.py [--episodes 5] [--planners vrnn,rrt] [--seed 0] [--json]

Real time cannot be hurried: about ``episodes`` x 2 x 20 s per planner.
"""

from __future__ import annotations

import argparse
import json
import math
import tempfile
import time
from pathlib import Path

import numpy as np

from cocarry.eval.episode_metrics import aggregate
from cocarry.eval.scenarios import resolve_scenarios
from cocarry.eval.sweep import run_sweep, tasks_for
from cocarry.robot.calibration import Calibration, load_calibration
from cocarry.robot.twin_eval import ros_master, run_twin_eval
from cocarry.robot.twin_physics import TwinPhysics
from cocarry.sim.scenario import Scenario


def physics_speed(seconds: float) -> dict:
    """Real-time factor of the twin's physics: both bases carry the table along a gentle curve
    (new twists every 1/30 s, as the bridge sends them) for ``seconds`` simulated seconds."""
    cal = load_calibration()
    scenario = Scenario(
        table_init=[300.0, 300.0, 0.0], goal=[1100.0, 100.0], obstacles=[], obstacle_sizes=[]
    )
    twin = TwinPhysics(cal, scenario)
    twin.advance(0.1)  # first-call costs
    twin.reset()
    steps = int(seconds * 30)
    start = time.perf_counter()
    for k in range(steps):
        turn = 0.3 * math.sin(k / 60)
        twin.set_twist("robot", -0.3, turn)
        twin.set_twist("human", 0.3, turn)
        twin.advance(1 / 30)
    wall = time.perf_counter() - start
    return {
        "simulated_s": steps / 30,
        "wall_s": wall,
        "real_time_factor": steps / 30 / wall,
        "mujoco_steps_per_s": steps / 30 / twin.model.opt.timestep / wall,
    }


def _cell(summary: dict) -> dict:
    return {
        "episodes": summary["episodes"],
        "success_rate": summary["success_rate"],
        "completion_time_mean_s": summary["completion_time_mean_s"],
        "outcomes": summary["outcomes"],
    }


def _compare(
    cal: Calibration,
    robot: str,
    human: str,
    scenarios: list[dict],
    seed: int,
    uri: str,
    latencies: list,
) -> dict:
    """``robot`` with ``human`` on ``scenarios``: in the simulator and on the twin."""
    with tempfile.TemporaryDirectory() as tmp:
        tasks = tasks_for(scenarios, robot, human, seed, clock="realtime")
        sim_runs = run_sweep(tasks, Path(tmp) / "sim", progress=False)
        sim = aggregate(sim_runs)
        twin = run_twin_eval(
            cal, robot, human, scenarios, seed=seed, out_dir=Path(tmp) / "twin", master_uri=uri
        )
    latencies += [
        v for r in twin["per_episode"] for v in (r["latency_ms"]["p50"], r["latency_ms"]["p99"])
    ]
    cell = {
        "sim": _cell(sim),
        "twin": {
            **_cell(twin),
            "bridge_success_rate": twin["bridge_success_rate"],
            "grip_force_mean_n": twin["grip_force_mean_n"],
            "latency_ms_p99_max": twin["latency_ms_p99_max"],
        },
        "per_scenario": [
            {
                "scenario": r["scenario"],
                "sim": s["outcome"],
                "sim_s": s["duration_s"],
                "twin": r["outcome"],
                "twin_bridge": r["bridge_outcome"],
                "twin_s": r["duration_s"],
            }
            for s, r in zip(sim_runs, twin["per_episode"], strict=True)
        ],
    }
    cell["success_gap_points"] = 100 * (cell["sim"]["success_rate"] - cell["twin"]["success_rate"])
    return cell


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--episodes", type=int, default=5)
    ap.add_argument("--planners", default="vrnn,rrt", help="comma-separated robot partners")
    ap.add_argument("--human", default="sim-human")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--physics-s", type=float, default=30.0)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    out: dict = {
        "maps": "unseen (built-in, sampled)",
        "episodes": args.episodes,
        "seed": args.seed,
        "human": args.human,
        "physics": physics_speed(args.physics_s),
    }
    if not args.json:
        print(f"twin physics: {json.dumps(out['physics'])}", flush=True)
    scenarios, _ = resolve_scenarios("unseen", args.episodes, args.seed, None)
    cal = load_calibration()
    latencies: list[float] = []
    with ros_master() as uri:  # one master for all: this process's ROS node cannot move
        for robot in args.planners.split(","):
            out[robot] = _compare(cal, robot, args.human, scenarios, args.seed, uri, latencies)
            if not args.json:
                print(f"{robot}: {json.dumps(out[robot])}", flush=True)
    p50s, p99s = latencies[0::2], latencies[1::2]
    out["latency_ms"] = {
        "p50_median_over_episodes": float(np.median(p50s)) if p50s else None,
        "p99_worst_episode": max(p99s, default=None),
        "meets_target": bool(p99s) and max(p99s) < 1000.0 / 30.0,
    }
    out["physics"]["meets_target"] = out["physics"]["real_time_factor"] >= 10.0
    if args.json:
        print(json.dumps(out, indent=2))
    else:
        print(f"latency: {json.dumps(out['latency_ms'])}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
