"""Argument types shared by every ``cocarry`` command, so bad values stop at the parser with
the option's name and exit code 2 (``argparse`` prints ``argument --episodes: ...``).

Counts: :func:`positive_int` (episodes, workers, samples ...), :func:`non_negative_int` (seeds,
figure counts), :func:`positive_float` (scales, rates). Output paths, checked before any work
starts: :func:`output_dir` (a directory that exists or can be created, and is writable) and
:func:`output_file` (a file path, not a directory, in a writable directory). Each check is also
available as a plain function (:func:`check_output_dir`, :func:`check_output_file`) raising
``ValueError`` that names the option, for paths known only after parsing.
"""

from __future__ import annotations

import argparse
import math
import os
from collections.abc import Callable
from pathlib import Path


def _integer(text: str) -> int:
    try:
        return int(text)
    except (TypeError, ValueError):
        raise argparse.ArgumentTypeError(f"must be an integer, got {text!r}") from None


def _at_least(text: str, low: int) -> int:
    value = _integer(text)
    if value < low:
        raise argparse.ArgumentTypeError(f"must be an integer >= {low}, got {text!r}")
    return value


def positive_int(text: str) -> int:
    """An integer >= 1."""
    return _at_least(text, 1)


def fold_count(text: str) -> int:
    """An integer >= 2: cross-validation folds (one is held out while the others train)."""
    return _at_least(text, 2)


def non_negative_int(text: str) -> int:
    """An integer >= 0 (seeds: numpy refuses negative ones)."""
    return _at_least(text, 0)


def _number(text: str) -> float:
    try:
        return float(text)
    except (TypeError, ValueError):
        raise argparse.ArgumentTypeError(f"must be a number, got {text!r}") from None


def fraction(text: str) -> float:
    """A number in [0, 1) (dead zones: a share of full deflection)."""
    value = _number(text)
    if not 0.0 <= value < 1.0:
        raise argparse.ArgumentTypeError(f"must be a number in [0, 1), got {text!r}")
    return value


def positive_float(text: str) -> float:
    """A finite number > 0."""
    value = _number(text)
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"must be a number > 0, got {text!r}")
    return value


def _writable_ancestor(path: Path) -> str | None:
    """Why files cannot be created at ``path`` (a directory to be, or a file's folder), or None:
    the nearest existing ancestor must be a directory this process may write into."""
    ancestor = path.absolute()
    while not ancestor.exists():
        if ancestor.parent == ancestor:
            break
        ancestor = ancestor.parent
    if not ancestor.is_dir():
        return f"{ancestor} is not a directory"
    if not os.access(ancestor, os.W_OK | os.X_OK):
        return f"directory {ancestor} is not writable"
    return None


def check_output_dir(path: str | os.PathLike[str], option: str) -> Path:
    """``path`` as a Path if it is (or can be created as) a writable directory; ``ValueError``
    naming ``option`` and the path otherwise. Nothing is created."""
    p = Path(path)
    if p.exists() and not p.is_dir():
        raise ValueError(f"{option} {p}: exists and is not a directory")
    problem = _writable_ancestor(p)
    if problem is not None:
        raise ValueError(f"{option} {p}: cannot write there ({problem})")
    return p


def check_output_file(path: str | os.PathLike[str], option: str) -> Path:
    """``path`` as a Path if a file can be written there (atomically: its directory must be
    writable); ``ValueError`` naming ``option`` and the path when it is a directory or its
    directory cannot be written. Nothing is created."""
    p = Path(path)
    if p.is_dir():
        raise ValueError(f"{option} {p}: is a directory, expected a file path")
    problem = _writable_ancestor(p.parent)
    if problem is not None:
        raise ValueError(f"{option} {p}: cannot write there ({problem})")
    return p


def _as_type(check: Callable[[str, str], Path]) -> Callable[[str], Path]:
    def parse(text: str) -> Path:
        try:
            return check(text, "path")
        except ValueError as exc:
            raise argparse.ArgumentTypeError(str(exc).removeprefix("path ")) from None

    parse.__name__ = check.__name__.removeprefix("check_")
    parse.__doc__ = f"argparse type: {check.__doc__}"
    return parse


output_dir = _as_type(check_output_dir)
output_file = _as_type(check_output_file)
