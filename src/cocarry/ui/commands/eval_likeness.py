"""``cocarry eval likeness``: how human-like saved runs are, by both judges.

Examples::

    cocarry eval likeness results/teams_vrnn results/teams_rrt --data DATA
    cocarry eval likeness person=OUT/person lead=OUT/lead --reference OUT/pairs --motion \\
        --json likeness.json --figure likeness.png

Each RUNS argument is an ``eval teams --out`` directory (its ``episodes/``) or any directory of
episode files, optionally named ``NAME=DIR`` (default: the directory's name). Every group is told
apart from the reference by the classifier of ``cocarry.eval.humanlike`` (held-out AUC, 0.5 =
indistinguishable, for the ``perceivable`` and ``all`` judges, and the features that give it
away) and, with ``--motion``, scored by the paper's model of real people
(``cocarry.eval.motion_judge``).

``--reference`` is ``data:SPLIT[,SPLIT...]`` of the ``--data`` dataset (default
``data:val,test_holdout,unseen_map``, the demonstrations ``cocarry reproduce`` judges against),
or a directory of human-human episodes. Runs on other maps than the demonstrations' differ from
them by their maps as well; for a matched reference, run pairs of people on the same
configurations (``eval teams --robot sim-human`` with the same ``--maps`` and ``--seed``: the same
scenarios and the same person at the human end) and pass their directory. Corrupt episode files
stop the command with their name, unless ``--skip-bad`` lists and leaves them out.

A group's folds and permutations are drawn from ``--seed`` and the group's name, so its numbers
do not depend on the groups judged beside it; another name draws other folds (an AUC moves by
about 0.03 with the folds alone).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from cocarry.ui.args import fold_count, non_negative_int, output_file, positive_int


def _group(text: str) -> tuple[str, Path]:
    """``NAME=DIR`` or ``DIR`` (named after the directory)."""
    name, sep, path = text.partition("=")
    if not sep:
        path = text
        name = Path(text).resolve().name
    if not name or not path:
        raise argparse.ArgumentTypeError(f"expected DIR or NAME=DIR, got {text!r}")
    return name, Path(path)


def add_likeness(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "likeness",
        help="how human-like saved runs are: the classifier's AUC and the paper's motion judge",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "runs",
        nargs="+",
        type=_group,
        metavar="RUNS",
        help="an `eval teams --out` directory or a directory of episodes, as DIR or NAME=DIR",
    )
    p.add_argument(
        "--reference",
        default=None,
        help="human-human episodes: data:SPLIT[,SPLIT...] of --data (default "
        "data:val,test_holdout,unseen_map) or a directory of episodes",
    )
    p.add_argument("--data", type=Path, default=None, help="dataset directory (for data:SPLIT)")
    p.add_argument(
        "--motion",
        action="store_true",
        help="also score each trajectory's motion under the paper's model of real people",
    )
    p.add_argument("--seed", type=non_negative_int, default=0, help="folds and permutations")
    p.add_argument(
        "--folds", type=fold_count, default=5, help="cross-validation folds, >= 2 (default 5)"
    )
    p.add_argument(
        "--repeats",
        type=positive_int,
        default=10,
        help="permutations per feature for its importance (default 10)",
    )
    p.add_argument("--json", type=output_file, default=None, help="write the results here")
    p.add_argument(
        "--figure", type=output_file, default=None, help="success against AUC per group (PNG)"
    )
    p.add_argument(
        "--skip-bad", action="store_true", help="list corrupt episode files and judge the rest"
    )
    p.set_defaults(func=run, command="eval likeness")


def run(args: argparse.Namespace) -> int:
    from cocarry.data.episode import EpisodeError
    from cocarry.eval.judge_runs import judge_runs, load_reference, load_runs
    from cocarry.eval.report import likeness_markdown, likeness_runs_figure, motion_figure
    from cocarry.io.atomic import atomic_write_text

    names = [name for name, _ in args.runs]
    repeated = sorted({n for n in names if names.count(n) > 1})
    if repeated:
        raise ValueError(f"RUNS: the group name(s) {repeated} are given twice; use NAME=DIR")
    bad: list[EpisodeError] = []
    source, reference = load_reference(args.reference, args.data, args.skip_bad, bad)
    groups = {name: load_runs(path, args.skip_bad, bad) for name, path in args.runs}
    result = {
        "reference": {"source": source, "episodes": len(reference)},
        "seed": args.seed,
        "folds": args.folds,
        "repeats": args.repeats,
        **judge_runs(
            reference,
            groups,
            seed=args.seed,
            folds=args.folds,
            repeats=args.repeats,
            motion=args.motion,
            reference_name="reference",
        ),
        "runs": {name: str(path) for name, path in args.runs},
        "bad_files": [str(b) for b in bad],
    }
    print(likeness_markdown(result), end="")
    for b in bad:
        print(f"skipped a bad episode file: {b}")
    if args.json is not None:
        atomic_write_text(args.json, json.dumps(result, indent=2) + "\n")
        print(f"-> {args.json}")
    if args.figure is not None:
        args.figure.parent.mkdir(parents=True, exist_ok=True)
        likeness_runs_figure(result, args.figure)
        print(f"-> {args.figure}")
        if args.motion:
            scored = any(g["n"] for g in result["motion_judge"]["groups"].values())
            motion = args.figure.with_name(args.figure.stem + "_motion.png")
            if scored:
                motion_figure(result, motion)
                print(f"-> {motion}")
            else:
                print("no motion figure: no trajectory is long enough for the motion judge")
    return 0
