"""Trivial partners: useful as baselines and in tests of the protocol."""

from __future__ import annotations

import numpy as np


class Idle:
    """Holds its end and never pushes."""

    def reset(self, scenario: dict) -> None:
        pass

    def act(self, obs: dict) -> np.ndarray:
        return np.zeros(2)


def idle(role: str, rng: np.random.Generator) -> Idle:
    return Idle()
