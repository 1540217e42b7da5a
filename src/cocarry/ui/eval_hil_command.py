"""``cocarry eval hil``: a robot partner with a human partner on many scenarios.

Examples::

    cocarry eval hil --robot vrnn-offline --human sim-human --maps unseen --data DATA --episodes 15 \\
        --out results/hil_vrnn --json results/hil_vrnn.json
    cocarry eval hil --robot rrt --human data:DATA/test_holdout --maps holdout --data DATA --out OUT --json J
    cocarry eval hil --robot mypkg.mod:factory --human sim-human --maps train --episodes 50 --workers 2 \\
        --backend ray --out OUT --json J

``--maps holdout|unseen`` takes the scenarios (and the ground truth for L2/FD/variance) from the
dataset's test_holdout / unseen_map demonstrations; any other value is a map set name or a map
YAML file, sampled with ``--seed``. Every episode is saved under OUT/episodes and cached: a
killed sweep continues where it stopped when run again.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def add_hil(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("hil", help="human-in-the-loop episodes of a robot with a human partner (Tables II, III)",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--robot", required=True, help="robot partner: name (vrnn, rrt, ...) or module:factory")
    p.add_argument("--human", default="sim-human", help="human partner, or data:DIR/SPLIT for playback")
    p.add_argument("--maps", default="holdout", help="holdout | unseen | a map set name | a map YAML file")
    p.add_argument("--data", type=Path, default=None, help="dataset directory (for holdout/unseen)")
    p.add_argument("--episodes", type=int, default=None, help="episodes (default: one per demonstration, or 20)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--max-steps", type=int, default=1000)
    p.add_argument("--out", type=Path, required=True, help="directory for episodes and the per-episode cache")
    p.add_argument("--json", type=Path, required=True, help="where to write the summary")
    p.add_argument("--workers", type=int, default=1, help="local worker processes (default 1)")
    p.add_argument("--backend", choices=("local", "ray"), default="local")
    p.add_argument("--ray-address", default=None, help="Ray cluster address (default: start a local Ray)")
    p.set_defaults(func=run, command="eval hil")


def run(args: argparse.Namespace) -> int:
    from cocarry.atomic import atomic_write_text
    from cocarry.data.episode import load_episode
    from cocarry.eval.episodes import aggregate, trajectory_comparison
    from cocarry.eval.runner import run_sweep, tasks_for
    from cocarry.eval.scenarios import resolve_scenarios

    scenarios, truth = resolve_scenarios(args.maps, args.episodes, args.seed, args.data)
    tasks = tasks_for(scenarios, args.robot, args.human, args.seed, ground_truth=truth, max_steps=args.max_steps)
    results = run_sweep(tasks, args.out, workers=args.workers, backend=args.backend, ray_address=args.ray_address)
    summary = {"robot": args.robot, "human": args.human, "maps": args.maps, "seed": args.seed, **aggregate(results)}
    if all(t is not None for t in truth):
        runs = [load_episode(r["episode"]) for r in results]
        summary["against_ground_truth"] = trajectory_comparison(runs, [load_episode(t) for t in truth])
    summary["per_episode"] = [{k: v for k, v in r.items() if k != "task"} for r in results]
    atomic_write_text(args.json, json.dumps(summary, indent=2))
    t = summary["completion_time_mean_s"]
    print(f"{args.robot} with {args.human} on {args.maps}: success {100 * summary['success_rate']:.1f} % of "
          f"{summary['episodes']}" + ("" if t is None else f", {t:.2f} +/- {summary['completion_time_std_s']:.2f} s"))
    return 0
