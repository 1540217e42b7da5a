"""Planning apart from control: a planner's cycles run on a worker thread.

A real-time planner's ``act`` runs at 30 Hz and must answer within a small bound whatever the
planner is doing. So ``act`` only *submits* what a cycle needs (the newest state, as plain data)
and *collects* whatever cycle finished last; :class:`PlanningThread` runs the cycles:

- ``submit(frame, request)``: the newest request replaces one that has not started yet (a
  planner that falls behind plans from the newest state, never from a queue of old ones);
- the worker runs ``plan(request)`` for one request at a time, as soon as there is one;
- ``latest()`` returns the newest finished :class:`Finished` (or None), never waiting;
- ``reset()`` (a new episode) drops the pending request and every result, including that of a
  cycle still running when it is called.

The planning code must release the GIL for most of a cycle (numba ``nogil`` kernels), or the
thread that calls ``act`` waits for it. Code that cannot (OMPL calling a Python validity checker)
hands the GIL over only at the interpreter's switch interval (5 ms by default); a thread made
with ``switch_interval`` lowers the process's interval to that, so that ``act`` waits at most
about that long. Planners whose cycles live in nogil kernels leave it alone: a long interval
also keeps the worker from interrupting ``act`` when a kernel returns. An exception raised by
``plan`` is re-raised by the next ``latest()``, so a broken planner fails the episode instead of
going quiet.

:func:`planning_summary` is the one form in which real-time planners report an episode
(``planning_stats()``, stored with each real-time episode); :class:`CycleLog` is what the model
planners keep of their cycles to give it.
"""

from __future__ import annotations

import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Generic, TypeVar

import numpy as np

R = TypeVar("R")


@dataclass(frozen=True)
class Finished(Generic[R]):
    """One finished cycle: the frame its request was made at, the result, and its wall time
    (s, from the start of the cycle to its end)."""

    frame: int
    result: R
    seconds: float


class PlanningThread(Generic[R]):
    """A daemon thread that runs ``plan`` on the newest submitted request (module docstring).
    ``name`` names the thread (for debuggers and profilers); ``switch_interval`` (s), if given,
    caps the interpreter's GIL switch interval once the thread starts."""

    def __init__(
        self,
        plan: Callable[[Any], R],
        name: str = "cocarry-planner",
        switch_interval: float | None = None,
    ) -> None:
        self._plan = plan
        self._name = name
        self._switch_interval = switch_interval
        self._cond = threading.Condition()
        self._request: tuple[int, Any] | None = None
        self._finished: Finished[R] | None = None
        self._error: BaseException | None = None
        self._generation = 0
        self._busy = False
        self._closed = False
        self._thread: threading.Thread | None = None
        self.completed = 0  # cycles finished since the last reset

    def submit(self, frame: int, request: Any) -> None:
        """Queue ``request`` (made at ``frame``) for the next cycle, replacing a waiting one."""
        with self._cond:
            if self._closed:
                raise RuntimeError("PlanningThread.submit after close()")
            self._request = (frame, request)
            if self._thread is None:
                if self._switch_interval is not None:
                    sys.setswitchinterval(min(sys.getswitchinterval(), self._switch_interval))
                self._thread = threading.Thread(target=self._run, name=self._name, daemon=True)
                self._thread.start()
            self._cond.notify()

    def latest(self) -> Finished[R] | None:
        """The newest finished cycle since the last reset (None before the first)."""
        with self._cond:
            if self._error is not None:
                error, self._error = self._error, None
                raise error
            return self._finished

    @property
    def busy(self) -> bool:
        """Whether a cycle is running or a request is waiting."""
        with self._cond:
            return self._busy or self._request is not None

    def reset(self) -> None:
        """Forget the waiting request and all results (a cycle in flight is discarded)."""
        with self._cond:
            self._generation += 1
            self._request = self._finished = self._error = None
            self.completed = 0

    def close(self, timeout: float = 5.0) -> None:
        """Stop the thread (after the cycle in flight, waiting up to ``timeout`` s for it)."""
        with self._cond:
            self._closed = True
            self._request = None
            self._cond.notify()
            thread = self._thread
        if thread is not None and thread is not threading.current_thread():
            thread.join(timeout)

    def _run(self) -> None:
        while True:
            with self._cond:
                while self._request is None and not self._closed:
                    self._cond.wait()
                if self._closed or self._request is None:  # no request: closed while waiting
                    return
                (frame, request), self._request = self._request, None
                generation, self._busy = self._generation, True
            start = time.perf_counter()
            error: BaseException | None = None
            try:
                result = self._plan(request)
            except BaseException as exc:  # handed to the caller by latest()
                error = exc
            took = time.perf_counter() - start
            with self._cond:
                self._busy = False
                if generation != self._generation:
                    continue
                if error is not None:
                    self._error = error
                else:
                    self._finished = Finished(frame, result, took)
                    self.completed += 1


def planning_summary(
    mode: str,
    cycle_s: Sequence[float],
    plan_ages: Sequence[int],
    frames: int,
    dt: float,
    fallback_frames: int,
    **extra: Any,
) -> dict[str, Any]:
    """An episode's planning as JSON-ready numbers: ``cycle_s`` the wall time of each finished
    cycle (s), ``plan_ages`` the age of the tracked plan at each frame it was tracked (frames
    of ``dt`` s), ``frames`` the frames the planner acted in; reported in ms and plans per
    second of episode time, with ``extra`` entries as given."""
    cycle = np.asarray(cycle_s, dtype=np.float64) * 1e3
    ages = np.asarray(plan_ages, dtype=np.float64) * dt * 1e3
    frames = max(1, frames)

    def pct(v: np.ndarray, q: float) -> float | None:
        return float(np.percentile(v, q)) if v.size else None

    return {
        "mode": mode,
        **extra,
        "cycles": int(cycle.size),
        "plans_per_s": cycle.size / (frames * dt),
        "cycle_ms_p50": pct(cycle, 50),
        "cycle_ms_p99": pct(cycle, 99),
        "fallback_frames": fallback_frames,
        "frames": frames,
        "plan_age_ms_p50": pct(ages, 50),
        "plan_age_ms_p99": pct(ages, 99),
        "plan_age_ms_max": pct(ages, 100),
    }


@dataclass
class CycleLog:
    """What a planner keeps of one episode's cycles (for overlays, logs and benchmarks): times
    in ms, ``plan_age_frames`` the age of the plan in use at each ``act`` (real time)."""

    late: int = 0  # cycles that took longer than the planner's own period
    fallback_frames: int = 0  # frames with no usable plan: the end complied with its partner
    history_ms: list[float] = field(default_factory=list)  # each finished cycle's wall time
    plan_age_frames: list[int] = field(default_factory=list)

    @property
    def cycles(self) -> int:
        """Finished cycles."""
        return len(self.history_ms)

    @property
    def plan_ms(self) -> float:
        """The last cycle's wall time (0 before the first)."""
        return self.history_ms[-1] if self.history_ms else 0.0

    def record(self, seconds: float, period_s: float) -> None:
        """A finished cycle that took ``seconds``, late when longer than ``period_s``."""
        self.late += seconds > period_s
        self.history_ms.append(seconds * 1e3)

    def summary(self, realtime: bool, frames: int, dt: float, **extra: Any) -> dict[str, Any]:
        """:func:`planning_summary` of these cycles over ``frames`` frames of ``dt`` s, with
        ``late_cycles`` and ``extra`` entries."""
        return planning_summary(
            "realtime" if realtime else "offline",
            [ms / 1e3 for ms in self.history_ms],
            self.plan_age_frames,
            frames,
            dt,
            self.fallback_frames,
            late_cycles=self.late,
            **extra,
        )
