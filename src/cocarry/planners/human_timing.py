"""When a robot end lets go: a person's reaction time before the first push, and brief idle
spells while carrying.

People at a joystick do not push from the first frame, and now and then they let go for a
moment (to look, to re-grip, to wait for the partner). A planner that pushes on every frame is
told from a person by that alone, whatever its route. :class:`Hesitation` gives a robot end the
same timing, drawn at the rates people show in the demonstrations:

- **reaction**: the end stays idle for ``start_latency_s`` times a factor drawn uniformly from
  [0.6, 1.4] (a person is quicker or slower on a given run) before its first push;
- **idle spells**: after that, on each frame a spell starts with probability ``rate * dt``; its
  length is exponential with mean ``spell_s``. During a spell the end pushes nothing.

The defaults are what either end of the default dataset's demonstrations does (its train split,
an end idle while ``|a|`` < the fluency threshold 0.05; ``docs/experiments.md``, 2026-12-24):
first push after 0.5 s on average, 0.08 spells per second after it, 0.36 s long on average. All
randomness comes from the generator given: same seed, same spells.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import numpy as np

START_LATENCY_S = 0.5  # mean time before the first push [s]
SPELL_RATE = 0.08  # idle spells per second after the first push [1/s]
SPELL_S = 0.36  # mean length of an idle spell [s]
_LATENCY_SPREAD = (0.6, 1.4)  # run-to-run factor on the reaction time


def check_timing(values: Mapping[str, float]) -> None:
    """ValueError naming each of the timing settings ``values`` (name -> seconds or rate per
    second) that is not a finite number >= 0."""
    bad = {
        k: v
        for k, v in values.items()
        if isinstance(v, bool)
        or not isinstance(v, (int, float))
        or not (math.isfinite(v) and v >= 0)
    }
    if bad:
        raise ValueError(f"{', '.join(bad)} must be finite and >= 0, got {bad}")


class Hesitation:
    """Whether a robot end is idle at each frame (module docstring). Call :meth:`reset` at the
    start of every episode, then :meth:`idle` once per frame, in frame order."""

    def __init__(
        self,
        rng: np.random.Generator,
        start_latency_s: float = START_LATENCY_S,
        rate: float = SPELL_RATE,
        spell_s: float = SPELL_S,
        dt: float = 1.0 / 30.0,
    ) -> None:
        check_timing({"start_latency_s": start_latency_s, "rate": rate, "spell_s": spell_s})
        if not dt > 0:
            raise ValueError(f"hesitation dt must be > 0, got {dt!r}")
        self.rng = rng
        self.start_latency_s, self.rate, self.spell_s, self.dt = start_latency_s, rate, spell_s, dt
        self._idle_frames = 0

    def reset(self) -> None:
        """A new episode: draw this run's reaction time."""
        factor = self.rng.uniform(*_LATENCY_SPREAD)
        self._idle_frames = round(self.start_latency_s * factor / self.dt)

    def idle(self) -> bool:
        """True when the end pushes nothing on this frame."""
        if self._idle_frames > 0:
            self._idle_frames -= 1
            return True
        if self.rate > 0 and self.rng.random() < self.rate * self.dt:
            self._idle_frames = round(self.rng.exponential(self.spell_s) / self.dt)
            if self._idle_frames > 0:
                self._idle_frames -= 1
                return True
        return False
