"""``cocarry train``: train the VRNN motion model, or a co-policy (``--model diffusion``,
``diffusion-h``, ``bc``: :mod:`cocarry.models.policy_training`), on a dataset directory.

Examples::

    cocarry train --data /tmp/cocarry_default --out runs/vrnn
    cocarry train --data DIR --out runs/vrnn --config fast   # 10-min schedule (presets/fast.yaml)
    cocarry train --data DIR --out runs/vrnn --config my.yaml --epochs 50 --seed 1
    cocarry train --data DIR --out runs/vrnn --resume        # continue a killed run exactly
    cocarry train --print-config > my.yaml                   # the documented defaults
    cocarry train --config rollout --epochs 4 --print-config # what that run would use
    cocarry train --model diffusion --data DIR --out runs/diffusion --config fast
    cocarry train --model bc --print-config                  # that model's defaults

The run directory gets ``config.yaml``, ``last.pt`` (every epoch), ``best.pt`` (best
validation loss), ``history.json`` and TensorBoard logs under ``tb/`` (``tensorboard
--logdir RUN/tb``). Load the result with ``cocarry.models.load_model(RUN)`` (VRNN) or
``cocarry.models.copolicy.load_policy(RUN)`` (co-policies).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from cocarry.ui.args import non_negative_int, output_dir, positive_int

MODELS = ("vrnn", "diffusion", "diffusion-h", "bc")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "train",
        help="train the VRNN motion model",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "--model",
        choices=MODELS,
        default="vrnn",
        help="what to train: the VRNN motion model (default) or a co-policy",
    )
    p.add_argument("--data", type=Path, help="dataset directory (train/ and val/ splits)")
    p.add_argument("--out", type=output_dir, help="run directory")
    p.add_argument(
        "--config",
        help="YAML configuration file, or the name of a packaged one: 'fast' (VRNN: reaches the "
        "validation plateau in about 9 minutes; co-policies: the shipped checkpoints' "
        "schedule, within 15 minutes); missing keys keep the model's defaults",
    )
    p.add_argument("--epochs", type=positive_int, help="override the maximum number of epochs")
    p.add_argument("--seed", type=non_negative_int, help="override the seed")
    p.add_argument(
        "--resume", action="store_true", help="continue the run in --out from its last.pt"
    )
    p.add_argument(
        "--threads",
        type=positive_int,
        help="torch intra-op threads (VRNN default 1 per shard: the config's 'shards' already "
        "runs one thread per core, which these small matrix products use better; co-policy "
        "default 2, one per core)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--json", action="store_true", help="print the final summary as JSON")
    p.add_argument(
        "--print-config",
        action="store_true",
        help="print the configuration a run would use (the defaults, or --config's, with "
        "--epochs and --seed applied) and exit",
    )
    p.set_defaults(func=run, command="train")


def run(args: argparse.Namespace) -> int:
    if args.model != "vrnn":
        return _run_policy(args)
    from cocarry.models.training_config import TrainConfig, config_yaml, load_config

    config = load_config(args.config) if args.config else None
    overrides = {"epochs": args.epochs, "seed": args.seed}
    if args.print_config:
        sys.stdout.write(config_yaml((config or TrainConfig()).with_overrides(**overrides)))
        return 0
    if args.data is None or args.out is None:
        raise ValueError("--data and --out are required")
    import torch

    from cocarry.eval.figures import training_futures_figure
    from cocarry.models.training import train

    torch.set_num_threads(args.threads or 1)
    summary = train(
        args.data,
        args.out,
        config,
        overrides=overrides,
        resume=args.resume,
        progress=not args.quiet and sys.stderr.isatty(),
        log=lambda line: print(line, flush=True),
        figure=training_futures_figure,
    )
    _print_summary(args, summary)
    return 0


def _run_policy(args: argparse.Namespace) -> int:
    from cocarry.models.policy_config import config_yaml, default_config, load_policy_config

    config = load_policy_config(args.config, args.model) if args.config else None
    if args.print_config:
        shown = (config or default_config(args.model)).with_overrides(
            epochs=args.epochs, seed=args.seed
        )
        sys.stdout.write(config_yaml(shown))
        return 0
    if args.data is None or args.out is None:
        raise ValueError("--data and --out are required")
    import torch

    from cocarry.models.policy_training import train_policy

    torch.set_num_threads(args.threads or 2)
    if config is None and not args.resume:
        config = default_config(args.model)
    summary = train_policy(
        args.data,
        args.out,
        config,
        # the model too: resuming another model's run is refused, naming both
        overrides={"model": args.model, "epochs": args.epochs, "seed": args.seed},
        resume=args.resume,
        progress=not args.quiet and sys.stderr.isatty(),
        log=lambda line: print(line, flush=True),
    )
    _print_summary(args, summary)
    return 0


def _print_summary(args: argparse.Namespace, summary: dict) -> None:
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        best = summary["best"]
        print(
            f"done: {summary['epochs']} epochs ({summary['stop_reason']}), best val loss "
            f"{best['val_loss']:.4f} at epoch {best['epoch']}, {summary['wall_s']:.0f} s "
            f"-> {summary['run_dir']}"
        )
