"""The ``cocarry`` command line. Each subcommand lives in its own module with a ``register``
function that adds its parser; this file only assembles them and maps errors to exit codes.

Exit codes: 0 success, 1 the job ran but failed its goal, 2 bad usage or input, 130 interrupted.
Bad input is any ValueError (MapError, PartnerError, StudyError ...) or OSError a command
raises: it is printed as one line naming the file, option or value, never as a traceback.
Counts and output paths are checked by the parser itself (:mod:`cocarry.ui.args`), which
exits with 2 (``SystemExit``) and names the option.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

from cocarry import __version__

# Subcommand modules, in the order `cocarry --help` lists them.
COMMAND_MODULES = (
    "cocarry.ui.commands.reproduce",
    "cocarry.ui.commands.showcase",
    "cocarry.ui.commands.play",
    "cocarry.ui.commands.maps",
    "cocarry.ui.commands.data",
    "cocarry.ui.commands.study",
    "cocarry.ui.commands.train",
    "cocarry.ui.commands.model",
    "cocarry.ui.commands.eval",
    "cocarry.ui.commands.serve",
    "cocarry.ui.commands.robot",
    "cocarry.ui.commands.twin",
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="cocarry",
        description=(
            "Human-robot cooperative table carrying: simulate, record, learn, plan, evaluate."
        ),
    )
    parser.add_argument("--version", action="version", version=f"cocarry {__version__}")
    sub = parser.add_subparsers(title="commands", metavar="COMMAND")
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    try:  # also around the subcommands' imports (torch, numba, pygame): Ctrl+C may land there
        return _run(argv)
    except KeyboardInterrupt:
        print("cocarry: interrupted", file=sys.stderr)
        return 130


def _run(argv: Sequence[str] | None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not hasattr(args, "func"):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except (ValueError, OSError) as exc:  # bad input (PartnerError, MapError ... are ValueErrors)
        print(f"cocarry {args.command}: error: {error_message(exc)}", file=sys.stderr)
        return 2


def error_message(exc: BaseException) -> str:
    """One line for the user: an OSError as ``PATH: reason`` (``/out/x.json: Permission
    denied``), anything else its message, newlines folded."""
    if isinstance(exc, OSError) and exc.strerror:
        paths = [str(p) for p in (exc.filename, exc.filename2) if p is not None]
        text = f"{' -> '.join(paths)}: {exc.strerror}" if paths else exc.strerror
    else:
        text = str(exc) or type(exc).__name__
    return " ".join(text.split())


if __name__ == "__main__":
    sys.exit(main())
