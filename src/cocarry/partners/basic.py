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


class Follower:
    """An ideal follower: reads its partner's push from the force sensor at its handle
    (``obs["partner_force"]``) and adds its own in the same direction, either the same amount
    (``effort="match"``) or full force (``effort="full"``, keeping the last direction while
    the partner lets go). It never has an opinion of its own, so with it the team goes where,
    and about as fast as, the partner would like: a reference for what a robot adds by leading.
    """

    wants_partner_force = True

    def __init__(self, effort: str = "match") -> None:
        if effort not in ("match", "full"):
            raise ValueError(f"follower effort must be 'match' or 'full', got {effort!r}")
        self.effort = effort
        self._direction = np.zeros(2)

    def reset(self, scenario: dict) -> None:
        self._direction = np.zeros(2)

    def act(self, obs: dict) -> np.ndarray:
        force = np.clip(np.asarray(obs["partner_force"], dtype=np.float64), -1.0, 1.0)
        if self.effort == "match":
            return force
        norm = float(np.hypot(*force))
        if norm > 0.05:  # below the tremor of a stick held still: keep the last direction
            self._direction = force / norm
        return self._direction.copy()


def follower(role: str, rng: np.random.Generator, effort: str = "match") -> Follower:
    return Follower(effort)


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
