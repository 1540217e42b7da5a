"""``cocarry play``: placeholder until the play window lands."""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("play", help="carry the table in a window (keyboard or joysticks)")
    p.set_defaults(func=lambda a: 0, command="play")
