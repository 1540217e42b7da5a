"""Per-episode measurements for human-in-the-loop evaluation (facts sections 5 and 8).

Everything here is a pure function of an :class:`~cocarry.data.episode.Episode`, so results
can be cached per episode and aggregated later in any grouping.
"""

from __future__ import annotations

from typing import Any, Sequence

import numpy as np

from cocarry.data.dataset import fluency_flags
from cocarry.data.episode import Episode


def episode_summary(ep: Episode) -> dict[str, Any]:
    """Outcome, duration, interaction-force statistics and fluency shares of one episode."""
    f = np.abs(ep.interaction_force)
    flags = fluency_flags(ep.actions)
    return {
        "scenario": ep.scenario_name,
        "outcome": ep.outcome,
        "success": bool(ep.success),
        "steps": int(ep.n_steps),
        "duration_s": float(ep.duration),
        "interaction_force_mean_abs": float(f.mean()) if len(f) else 0.0,
        "interaction_force_p95_abs": float(np.percentile(f, 95)) if len(f) else 0.0,
        "fluency": {name: float(v.mean()) if len(v) else 0.0 for name, v in flags.items()},
        "return": float(ep.rewards.sum()),
    }


def _stats(values: Sequence[float]) -> dict[str, float | None]:
    v = np.asarray(values, dtype=np.float64)
    if v.size == 0:
        return {"mean": None, "std": None, "n": 0}
    return {"mean": float(v.mean()), "std": float(v.std()), "n": int(v.size)}


def aggregate(summaries: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Team-level numbers over episodes: success rate, completion time of the successful runs
    (mean +/- std, s), collisions by kind, interaction force and fluency."""
    n = len(summaries)
    ok = [s for s in summaries if s["success"]]
    times = [s["duration_s"] for s in ok]
    outcomes = [s["outcome"] for s in summaries]
    fluency_keys = sorted({k for s in summaries for k in s["fluency"]})
    return {
        "episodes": n,
        "success_rate": len(ok) / n if n else 0.0,
        "completion_time_mean_s": float(np.mean(times)) if times else None,
        "completion_time_std_s": float(np.std(times)) if times else None,
        "outcomes": {k: outcomes.count(k) for k in ("success", "obstacle", "wall", "timeout")},
        "interaction_force_mean_abs": _stats([s["interaction_force_mean_abs"] for s in summaries]),
        "fluency": {k: _stats([s["fluency"][k] for s in summaries])["mean"] for k in fluency_keys},
    }
