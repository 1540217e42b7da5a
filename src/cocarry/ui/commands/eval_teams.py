"""``cocarry eval teams``: a robot partner with a human partner on many scenarios.

Examples::

    cocarry eval teams --robot vrnn-offline --human sim-human --maps data:unseen --data DATA \\
        --episodes 15 --out results/teams_vrnn --json results/teams_vrnn.json
    cocarry eval teams --robot rrt --human data:DATA/test_holdout --maps data:holdout --data DATA \\
        --out OUT --json J
    cocarry eval teams --robot vrnn --human sim-human --maps unseen --episodes 20 --out OUT --json J
    cocarry eval teams --robot mypkg.mod:factory --human sim-human --maps train --episodes 50 \\
        --workers 2 --backend ray --out OUT --json J

``--maps`` is a built-in map set (train, train4, unseen, wall, maze; see ``cocarry maps``) or a map
YAML file, sampled with ``--seed`` (no ground truth); or ``data:SPLIT`` (``data:holdout``,
``data:unseen``, ``data:test_holdout``, ``data:unseen_map``, ``data:val``, ...), which takes the
scenarios, and the ground truth for L2/FD/variance, from the demonstrations of that split of the
``--data`` dataset. Every episode is saved under OUT/episodes and cached: a killed sweep
continues where it stopped when run again.

``--clock``: the real-time planners (``vrnn``, ``rrt``, ``diffusion``, ``diffusion-h``,
``bc``) plan on threads of their own, so their
episodes run paced at 30 Hz of wall time, the robot's actions arriving as late as its compute
makes them (``realtime``, what a person playing meets; about one episode length of wall time per
episode and worker). Their ``-offline`` forms wait for every cycle and run as fast as the
machine allows (``offline``, reproducible). The summary says which clock its numbers came from,
and for real time adds act latency, plans per second, plan age and fallback frames.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from cocarry.ui.args import non_negative_int, output_dir, output_file, positive_int


def add_teams(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "teams",
        aliases=["hil"],
        help="episodes of a robot with a (simulated or replayed) human partner (Tables II, III)",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "--robot", required=True, help="robot partner: name (vrnn, rrt, ...) or module:factory"
    )
    p.add_argument(
        "--human", default="sim-human", help="human partner, or data:DIR/SPLIT for playback"
    )
    p.add_argument(
        "--maps",
        default="data:holdout",
        help="a built-in map set (train, unseen, ...) | a map YAML file | data:SPLIT, "
        "a dataset split with ground truth (data:holdout, data:unseen, data:val, ...; "
        "default data:holdout)",
    )
    p.add_argument(
        "--data", type=Path, default=None, help="dataset directory (for --maps data:SPLIT)"
    )
    p.add_argument(
        "--episodes",
        type=positive_int,
        default=None,
        help="episodes (default: one per demonstration, or 20)",
    )
    p.add_argument("--seed", type=non_negative_int, default=0)
    p.add_argument("--max-steps", type=positive_int, default=1000)
    p.add_argument(
        "--out",
        type=output_dir,
        required=True,
        help="directory for episodes and the per-episode cache",
    )
    p.add_argument("--json", type=output_file, required=True, help="where to write the summary")
    p.add_argument(
        "--workers", type=positive_int, default=1, help="local worker processes (default 1)"
    )
    p.add_argument(
        "--clock",
        choices=("auto", "offline", "realtime"),
        default="auto",
        help="realtime: pace episodes at 30 Hz of wall time and apply the robot's actions as late "
        "as its compute time makes them, as a person playing meets it; offline: wait for every "
        "action (reproducible); auto (default): realtime for the real-time planners (vrnn, rrt, "
        "diffusion, diffusion-h, bc), "
        "offline for everything else",
    )
    p.add_argument("--backend", choices=("local", "ray"), default="local")
    p.add_argument(
        "--ray-address", default=None, help="Ray cluster address (default: start a local Ray)"
    )
    p.set_defaults(func=run, command="eval teams")


def run(args: argparse.Namespace) -> int:
    from cocarry.data.episode import load_episode
    from cocarry.eval.episode_metrics import aggregate, trajectory_comparison
    from cocarry.eval.scenarios import resolve_scenarios
    from cocarry.eval.sweep import check_partner, run_sweep, tasks_for
    from cocarry.io.atomic import atomic_write_text

    scenarios, truth = resolve_scenarios(args.maps, args.episodes, args.seed, args.data)
    tasks = tasks_for(
        scenarios,
        args.robot,
        args.human,
        args.seed,
        ground_truth=truth,
        max_steps=args.max_steps,
        clock=args.clock,
    )
    for option, role, spec in (("--robot", "robot", args.robot), ("--human", "human", args.human)):
        try:  # before the sweep writes anything: a partner that cannot play every task
            check_partner(spec, tasks, role)
        except ValueError as exc:
            raise ValueError(f"{option}: {exc}") from None
    results = run_sweep(
        tasks, args.out, workers=args.workers, backend=args.backend, ray_address=args.ray_address
    )
    summary = {
        "robot": args.robot,
        "human": args.human,
        "maps": args.maps,
        "seed": args.seed,
        "workers": args.workers,
        "clock": "offline",
        **aggregate(results),
    }  # aggregate says "realtime" when it was
    truth_files = [t for t in truth if t is not None]
    if len(truth_files) == len(truth):  # every scenario has its demonstration
        runs = [load_episode(r["episode"]) for r in results]
        summary["against_ground_truth"] = trajectory_comparison(
            runs, [load_episode(t) for t in truth_files]
        )
    summary["per_episode"] = [{k: v for k, v in r.items() if k != "task"} for r in results]
    atomic_write_text(args.json, json.dumps(summary, indent=2))
    t = summary["completion_time_mean_s"]
    print(
        f"{args.robot} with {args.human} on {args.maps} ({summary['clock']} clock): "
        f"success {100 * summary['success_rate']:.1f} % of {summary['episodes']}"
        + ("" if t is None else f", {t:.2f} +/- {summary['completion_time_std_s']:.2f} s")
    )
    planner = summary.get("planner")
    if planner is not None:
        print(
            f"  real time: act p99 {summary['act_ms_p99']['max']:.1f} ms (worst episode), "
            f"{planner['plans_per_s']['mean']:.1f} plans/s, "
            f"plan age p99 {planner['plan_age_ms_p99']['max']:.0f} ms (worst episode), "
            f"no plan in {100 * planner['fallback_frame_share']:.1f} % of frames, "
            f"{planner['degraded_cycles']} degraded cycles"
        )
    return 0
