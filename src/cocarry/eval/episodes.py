"""Per-episode measurements for human-in-the-loop evaluation (facts sections 5 and 8).

Everything here is a pure function of an :class:`~cocarry.data.episode.Episode`, so results
can be cached per episode and aggregated later in any grouping.
"""

from __future__ import annotations

from typing import Any, Sequence

import numpy as np

from cocarry.data.dataset import fluency_flags
from cocarry.data.episode import Episode

from .metrics import DIM_NAMES, FD_UNIT, frechet_distance, frechet_per_dim, l2_distance, temporal_variance, unwrap_headings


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


def _resampled(poses: np.ndarray, n: int) -> np.ndarray:
    """A trajectory's poses at ``n`` evenly spaced moments of its own duration."""
    t = np.linspace(0, len(poses) - 1, n)
    p = unwrap_headings(poses[None], poses[0, 2])[0]
    return np.stack([np.interp(t, np.arange(len(p)), p[:, d]) for d in range(3)], axis=1)


def trajectory_comparison(runs: list[Episode], truths: list[Episode], points: int = 60) -> dict[str, Any]:
    """Table III: trajectories (resampled to ``points`` moments of their own duration, so runs
    of different lengths compare) against their ground-truth demonstrations: L2 summed over the
    moments and averaged over runs, Frechet distance per dimension (10^3), variance per
    dimension; and the ground truth's own variance."""
    a = np.stack([_resampled(e.poses, points) for e in runs])
    b = np.stack([_resampled(e.poses, points) for e in truths])
    b = unwrap_headings(b, a[:, 0, 2])
    l2 = [l2_distance(x[None], y) for x, y in zip(a, b)]
    return {
        "runs": len(runs),
        "l2": float(np.mean(l2)),
        "fd_1e3": frechet_distance(a, b) / FD_UNIT,
        "fd_1e3_per_dim": dict(zip(DIM_NAMES, (frechet_per_dim(a, b) / FD_UNIT).tolist())),
        "variance": dict(zip(DIM_NAMES, temporal_variance(a).tolist())),
        "variance_truth": dict(zip(DIM_NAMES, temporal_variance(b).tolist())),
    }
