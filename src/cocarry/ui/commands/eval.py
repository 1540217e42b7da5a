r"""``cocarry eval``: evaluations. ``cocarry eval plans`` compares sampled plans with held-out
demonstrations (the paper's Table I): L2, Frechet distance (overall and per x, y, theta) and
variance, plus a figure of sampled futures on a few maps. ``cocarry eval teams`` plays a robot
with a human partner on many scenarios (Tables II, III); ``cocarry eval likeness`` judges how
human-like saved runs are.

Examples::

    cocarry eval plans --data /tmp/cocarry_default --split unseen_map \
        --json results/plans_unseen.json
    cocarry eval plans --data DIR --split test_holdout --model runs/vrnn --samples 32

Each evaluation is a sub-subcommand registered by a function in ``EVAL_COMMANDS``.
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

from cocarry.ui.args import check_output_file, non_negative_int, output_file, positive_int
from cocarry.ui.commands.eval_likeness import add_likeness
from cocarry.ui.commands.eval_teams import add_teams

if TYPE_CHECKING:  # imported where used: it loads matplotlib
    from cocarry.eval.plans import PlanSource

PLANS_SPLITS = ("test_holdout", "unseen_map")


def _plans_split(value: str) -> str:
    """``--split`` of ``eval plans``: ``test_holdout`` or ``unseen_map``, or the same split in
    the ``data:SPLIT`` form of ``eval teams --maps`` (``data:holdout``, ``data:unseen_map``, ...).
    A bare ``holdout``/``unseen`` is refused, as in ``--maps``, where it would name a map set."""
    from cocarry.eval.scenarios import dataset_split

    try:
        split = value if value in PLANS_SPLITS else dataset_split(value)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    if split not in PLANS_SPLITS:
        raise argparse.ArgumentTypeError(
            f"{value!r}: plans are scored on a held-out dataset split: test_holdout or unseen_map "
            f"(or data:holdout, data:unseen)"
        )
    return split


def _register_plans(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "plans",
        help="sampled plans vs held-out demonstrations (Table I)",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--data", type=Path, required=True, help="dataset directory")
    p.add_argument(
        "--split",
        type=_plans_split,
        required=True,
        metavar="{test_holdout,unseen_map}",
        help="dataset split of held-out demonstrations: test_holdout or unseen_map, also "
        "spelled data:holdout / data:unseen as in `eval teams --maps`",
    )
    p.add_argument(
        "--model",
        help="run directory, checkpoint, or the name of a shipped model: 'default' "
        "(the default) or 'paper' (the paper authors' model, trained on real people)",
    )
    p.add_argument("--json", type=output_file, required=True, help="where to write the results")
    p.add_argument("--figure", type=output_file, help="figure path (default: next to --json, .png)")
    p.add_argument(
        "--samples", type=positive_int, default=16, help="futures per start time (default 16)"
    )
    p.add_argument(
        "--horizon", type=positive_int, default=90, help="frames predicted (default 90 = 3 s)"
    )
    p.add_argument(
        "--every", type=positive_int, default=30, help="frames between start times (default 30)"
    )
    p.add_argument("--seed", type=non_negative_int, default=0)
    p.add_argument(
        "--maps", type=non_negative_int, default=4, help="maps in the figure per source (default 4)"
    )
    p.add_argument(
        "--sources",
        type=lambda v: v.split(","),
        default=["vrnn", "rrt"],
        help="comma-separated plan sources: vrnn, rrt (default: both)",
    )
    p.set_defaults(func=_run_plans, command="eval plans")


EVAL_COMMANDS = (_register_plans, add_teams, add_likeness)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "eval",
        help="evaluate planners against demonstrations",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    evals = p.add_subparsers(title="evaluations", metavar="EVALUATION")
    for add in EVAL_COMMANDS:
        add(evals)
    p.set_defaults(func=lambda args: p.print_help() or 2, command="eval")


def _run_plans(args: argparse.Namespace) -> int:
    from cocarry.data.dataset import episode_files, load_split
    from cocarry.eval.figures import futures_figure, save_figure
    from cocarry.eval.plans import RRTPlans, VRNNPlans, evaluate_plans
    from cocarry.io.atomic import atomic_write_text
    from cocarry.models.checkpoint import load_model

    figure = check_output_file(args.figure or args.json.with_suffix(".png"), "--figure")
    episodes = load_split(args.data, args.split)
    if not episodes:
        raise ValueError(f"{args.data}: split {args.split!r} has no episodes")
    unknown = sorted(set(args.sources) - {"vrnn", "rrt"})
    if unknown:
        raise ValueError(f"--sources: unknown plan source(s) {unknown}; choose from vrnn, rrt")
    model = load_model(args.model) if "vrnn" in args.sources else None
    history = 30 if model is None else model.history_steps * model.frame_skip  # same start times
    step = 1 if model is None else model.frame_skip  # ... and the same scored frames
    makers: dict[str, Callable[[], PlanSource]] = {
        "rrt": lambda: RRTPlans(history_frames=history, frame_step=step),
    }
    if model is not None:  # "vrnn" is among the sources
        makers["vrnn"] = lambda: VRNNPlans(model)
    names = [p.name for p in episode_files(args.data, args.split)]
    results, panels = {}, []
    for source in args.sources:
        result = evaluate_plans(
            makers[source](),
            episodes,
            n_samples=args.samples,
            horizon_frames=args.horizon,
            start_every=args.every,
            seed=args.seed,
            figure_maps=args.maps,
            names=names,
        )
        results[source] = result.summary
        panels += result.panels
    summary = {
        "data": str(args.data),
        "split": args.split,
        "model": None if model is None else model.meta.get("checkpoint"),
        "sources": results,
        "figure": str(figure),
    }
    atomic_write_text(args.json, json.dumps(summary, indent=2) + "\n")
    if panels:
        figure.parent.mkdir(parents=True, exist_ok=True)
        save_figure(futures_figure(panels), str(figure))
    print(
        f"{args.split}: {'source':<12} {'L2':>8} {'FD 1e3':>9} "
        f"{'var x':>8} {'var y':>8} {'var th':>7}"
    )
    for s in results.values():
        v = s["variance"]
        print(
            f"{'':<{len(args.split) + 1}} {s['source']:<12} {s['l2']:8.1f} {s['fd_1e3']:9.2f} "
            f"{v['x']:8.1f} {v['y']:8.1f} {v['theta']:7.3f}"
        )
    print(f"-> {args.json}")
    return 0
