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


class Playback:
    """Replays a recorded action sequence open loop (the paper's "human data playback"),
    then holds still once the recording runs out."""

    def __init__(self, actions: np.ndarray, name: str = "playback") -> None:
        a = np.asarray(actions, dtype=np.float64)
        if a.ndim != 2 or a.shape[1] != 2 or not np.all(np.isfinite(a)):
            raise ValueError(f"playback actions must be a finite (T, 2) array, got shape {a.shape}")
        self.actions = a
        self.name = name

    def reset(self, scenario: dict) -> None:
        pass

    def act(self, obs: dict) -> np.ndarray:
        t = int(obs["step"])
        return self.actions[t] if t < len(self.actions) else np.zeros(2)
