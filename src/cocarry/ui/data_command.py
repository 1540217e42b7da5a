"""``cocarry data``: build and inspect demonstration datasets.

Each action is one function decorated with :func:`action`, which adds its parser to the
``data`` subcommand and points it at a ``run`` callable; adding an action (``info``, ``replay``,
``import``, ``export``...) is one such function::

    @action
    def _info(sub):
        p = sub.add_parser("info", help="...")
        p.add_argument("dir")
        return run_info          # run_info(args) -> exit code
"""

from __future__ import annotations

import argparse
import json
from typing import Callable

_ACTIONS: list[Callable[[argparse._SubParsersAction], Callable[[argparse.Namespace], int]]] = []


def action(add: Callable[[argparse._SubParsersAction], Callable[[argparse.Namespace], int]]):
    """Register ``add(subparsers) -> run``: it adds one action's parser and returns the
    function that runs it."""
    _ACTIONS.append(add)
    return add


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("data", help="build and inspect demonstration datasets",
                       description="Build and inspect demonstration datasets.")
    actions = p.add_subparsers(title="actions", metavar="ACTION")
    for add in _ACTIONS:
        before = set(actions.choices)
        run = add(actions)
        for name in set(actions.choices) - before:
            actions.choices[name].set_defaults(func=run, command=f"data {name}")

    def usage(args: argparse.Namespace) -> int:
        p.print_help()
        return 2

    p.set_defaults(func=usage, command="data")


@action
def _build(sub: argparse._SubParsersAction) -> Callable[[argparse.Namespace], int]:
    p = sub.add_parser(
        "build",
        help="build the default synthetic dataset (simulated pairs of people)",
        description="Build the paper-sized synthetic dataset: 339 train+val demonstrations by 5 "
        "simulated pairs on the 63 training configurations, 15 holdout and 15 unseen-map ones by "
        "new pairs. Rerunning into the same directory resumes; another seed is refused.",
    )
    p.add_argument("--out", required=True, help="dataset directory (created; resumed if it holds this build)")
    p.add_argument("--seed", type=int, required=True, help="seed of the population, the plan and every episode")
    p.add_argument("--workers", type=int, default=2, help="worker processes (results do not depend on it; default 2)")
    p.add_argument("--quick", action="store_true", help="small version: 40 train/val, 5 + 5 test")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--json", action="store_true", help="print the manifest's summary as JSON")
    return _run_build


def _run_build(args: argparse.Namespace) -> int:
    from cocarry.data.build import build_dataset

    manifest = build_dataset(args.out, args.seed, workers=args.workers, progress=not args.no_progress, quick=args.quick)
    summary = {"out": args.out, "seed": manifest["seed"], "counts": manifest["counts"], "dyads": manifest["dyads"]["overall"]}
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        overall = summary["dyads"]
        counts = ", ".join(f"{k} {v}" for k, v in summary["counts"].items())
        print(f"dataset in {args.out} (seed {summary['seed']}): {counts}")
        print(f"dyad success rate {overall['success_rate']:.1%} ({overall['demonstrations']} demonstrations "
              f"in {overall['attempts']} attempts; failures {overall['failures']})")
    return 0
