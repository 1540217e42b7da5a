"""``cocarry reproduce``: the paper's experiments end to end, as a report (the main job).

Uses the default synthetic dataset (built if missing) and the checkpoint shipped with cocarry
(or trains a new one with --train), then writes OUT/report.md, OUT/metrics.json and figures.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from cocarry.ui.args import non_negative_int, output_dir, positive_int


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "reproduce",
        help="run the paper's experiments and write a report",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--out", type=output_dir, default="results/reproduce", help="output directory")
    p.add_argument(
        "--data",
        type=Path,
        default=None,
        help="dataset directory (default: OUT/dataset; built if missing)",
    )
    p.add_argument(
        "--model",
        default=None,
        help="checkpoint, run directory, or the name of a shipped model: "
        "'default' (the default) or 'paper' (the paper authors' model)",
    )
    p.add_argument(
        "--train",
        action="store_true",
        help="train a new model on the dataset first (the 'fast' preset, then the 'rollout' "
        "fine-tuning: about 11 minutes on 2 cores)",
    )
    p.add_argument(
        "--quick", action="store_true", help="tiny sizes (a smoke test; minutes become seconds)"
    )
    p.add_argument(
        "--seed", type=non_negative_int, default=0, help="seed of every random choice (default: 0)"
    )
    p.add_argument("--workers", type=positive_int, default=2, help="worker processes (default: 2)")
    p.add_argument(
        "--episodes",
        type=positive_int,
        default=None,
        help="episodes per Table III cell (default: 10, quick: 2)",
    )
    p.add_argument("--json", action="store_true", help="print metrics.json to stdout")
    p.set_defaults(func=run, command="reproduce")


def run(args: argparse.Namespace) -> int:
    from cocarry.eval.reproduce import Settings, reproduce

    if args.model is not None and args.train:
        raise ValueError("give either --model or --train, not both")
    settings = Settings.make(
        args.quick,
        seed=args.seed,
        train=args.train,
        workers=args.workers,
        episodes_per_cell=args.episodes,
    )
    metrics = reproduce(args.out, data=args.data, model=args.model, settings=settings)
    if args.json:
        print(json.dumps(metrics, indent=2, default=str))
    else:
        print(f"report: {args.out / 'report.md'}  (metrics: {args.out / 'metrics.json'})")
        for key, cell in metrics["table3_task"].items():
            print(f"  {key:<32} success {100 * cell['success_rate']:5.1f} %")
    return 0
