"""What every training configuration of cocarry (:mod:`~cocarry.models.training_config` for the
VRNN, :mod:`~cocarry.models.policy_config` for the co-policies) does the same way: fields that
carry their own help, the checks of their values, reading a mapping (a YAML file) into one, and
writing one back as commented YAML. Each error is a ``ValueError`` naming the field."""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import field, fields
from typing import Any, Protocol, Self, TypeVar

import yaml


class _Config(Protocol):
    def with_overrides(self, **changes: Any) -> Self: ...

    def to_dict(self) -> dict[str, Any]: ...


C = TypeVar("C", bound=_Config)


def opt(default: Any, help: str) -> Any:
    """A dataclass field with its ``--print-config`` help."""
    return field(default=default, metadata={"help": help})


def check_ints(config: Any, names: Iterable[str], minimum: int) -> None:
    """Each named field is an int (not a bool) of at least ``minimum``."""
    what = "a positive integer" if minimum == 1 else "a non-negative integer"
    for name in names:
        value = getattr(config, name)
        if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
            raise ValueError(f"config {name!r} must be {what}, got {value!r}")


def check_ranges(config: Any, ranges: Iterable[tuple[str, float, float, bool, bool]]) -> None:
    """Each ``(name, lo, hi, lo_inclusive, hi_inclusive)``: the field is a number in that
    interval."""
    for name, lo, hi, lo_ok, hi_ok in ranges:
        value = getattr(config, name)
        ok = isinstance(value, (int, float)) and not isinstance(value, bool)
        ok = (
            ok and (lo <= value if lo_ok else lo < value) and (value <= hi if hi_ok else value < hi)
        )
        if not ok:
            raise ValueError(
                f"config {name!r} must be a number in {'[' if lo_ok else '('}{lo}, {hi}"
                f"{']' if hi_ok else ')'}, got {value!r}"
            )


def known_values(cls: type, data: Any, where: str) -> dict[str, Any]:
    """``data`` as a dict of ``cls``'s fields: it must be a mapping of known keys only, and
    the float fields are made floats (YAML reads "1e-4" as a string and 1 as an int)."""
    if not isinstance(data, Mapping):
        raise ValueError(f"{where}: must be a mapping, got {type(data).__name__}")
    known = {f.name for f in fields(cls)}
    unknown = sorted(set(data) - known)
    if unknown:
        raise ValueError(f"{where}: unknown key(s) {unknown}; known: {sorted(known)}")
    values = dict(data)
    floats = {f.name for f in fields(cls) if f.type == "float"}
    for name in floats & set(values):
        try:
            values[name] = float(values[name])
        except (TypeError, ValueError):
            raise ValueError(f"{where}: {name!r} must be a number, got {values[name]!r}") from None
    return values


def yaml_lines(config: Any, skip: Iterable[str] = ()) -> list[str]:
    """One ``name: value  # help`` line per field of ``config``, but those in ``skip``."""
    skipped = set(skip)
    lines = []
    for f in fields(config):
        if f.name in skipped:
            continue
        value = yaml.safe_dump(getattr(config, f.name)).splitlines()[0]
        lines.append(f"{f.name}: {value}  # {f.metadata['help']}")
    return lines


def resumed(stored: C, asked: C | None, overrides: Mapping[str, Any], state_file: Any) -> C:
    """The configuration a ``--resume`` of the run in ``state_file`` trains with: the run's
    own (``stored``). Asking for another (``asked`` with ``overrides``; None and None-valued
    overrides ask for nothing) is a ``ValueError`` naming each differing field."""
    want, have = (asked or stored).with_overrides(**overrides).to_dict(), stored.to_dict()
    diff = [f"{k}={want[k]!r} (run has {have[k]!r})" for k in have if want[k] != have[k]]
    if diff:
        raise ValueError(
            f"{state_file}: --resume continues the run with its own configuration; "
            f"asked for a different {', '.join(diff)}"
        )
    return stored
