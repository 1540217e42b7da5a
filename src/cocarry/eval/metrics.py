"""Trajectory metrics of the paper ("Evaluation Metrics"), on arrays of poses.

Trajectories are arrays (n, T, d) -- n trajectories of T steps with d values per step
(typically x, y, theta). Headings must be continuous along time (see :func:`unwrap_headings`)
so that a turn through 0 is not a jump of 2 pi.

- :func:`l2_distance`: Euclidean distance to the ground truth at each step, summed over the
  trajectory, averaged over the trajectories.
- :func:`frechet_distance`: distance between Gaussians fitted to two sets of trajectories,
  each flattened to one vector; :func:`frechet_per_dim` does it for each value separately. The
  paper reports it in units of 10^3 (``FD_UNIT``).
- :func:`temporal_variance`: variance over time of each value, averaged over trajectories.
"""

from __future__ import annotations

import numpy as np

FD_UNIT = 1e3
DIM_NAMES = ("x", "y", "theta")


def _trajectories(a: np.ndarray, name: str) -> np.ndarray:
    a = np.asarray(a, dtype=np.float64)
    if a.ndim == 2:
        a = a[None]
    if a.ndim != 3 or a.shape[1] < 1:
        raise ValueError(f"{name} must be trajectories (n, T, d), got shape {a.shape}")
    if not np.isfinite(a).all():
        raise ValueError(f"{name} has non-finite values")
    return a


def unwrap_headings(
    poses: np.ndarray, reference: float | np.ndarray | None = None, axis_theta: int = 2
) -> np.ndarray:
    """Copy of poses (..., T, d) with column ``axis_theta`` made continuous along time; with
    ``reference`` (e.g. the last observed heading) each trajectory's first heading is moved
    by a multiple of 2 pi to within pi of it, so all trajectories of one start agree."""
    out = np.array(poses, dtype=np.float64, copy=True)
    th = np.unwrap(out[..., axis_theta], axis=-1)
    if reference is not None:
        ref = np.asarray(reference, dtype=np.float64)[..., None]
        th = th - 2 * np.pi * np.round((th[..., :1] - ref) / (2 * np.pi))
    out[..., axis_theta] = th
    return out


def l2_distance(pred: np.ndarray, truth: np.ndarray) -> float:
    """Mean over the n predictions (n, T, d) of the summed per-step Euclidean distance to the
    ground truth (T, d) (or (n, T, d), one truth per prediction)."""
    p = _trajectories(pred, "pred")
    t = np.asarray(truth, dtype=np.float64)
    if t.shape != p.shape[1:] and t.shape != p.shape:
        raise ValueError(f"truth must have shape {p.shape[1:]} or {p.shape}, got {t.shape}")
    return float(np.linalg.norm(p - t, axis=-1).sum(axis=1).mean())


def _gaussian(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    flat = a.reshape(len(a), -1)
    mu = flat.mean(axis=0)
    cov = (
        np.atleast_2d(np.cov(flat, rowvar=False, bias=True))
        if len(flat) > 1
        else np.zeros((flat.shape[1],) * 2)
    )
    return mu, cov


def gaussian_frechet(mu1: np.ndarray, cov1: np.ndarray, mu2: np.ndarray, cov2: np.ndarray) -> float:
    """||mu1 - mu2||^2 + Tr(S1 + S2 - 2 sqrtm(S1 S2)) (the Frechet / 2-Wasserstein distance
    between Gaussians). Tr sqrtm(S1 S2) is computed as the sum of the square roots of the
    eigenvalues of the symmetric S1^1/2 S2 S1^1/2, which has the same eigenvalues: real and
    stable also when the covariances are singular (a handful of trajectories in a high
    dimension), where sqrtm of the product itself is not."""
    diff = mu1 - mu2
    w, v = np.linalg.eigh(np.atleast_2d(cov1))
    root1 = (v * np.sqrt(np.clip(w, 0.0, None))) @ v.T
    inner = root1 @ np.atleast_2d(cov2) @ root1
    trace_covmean = float(
        np.sqrt(np.clip(np.linalg.eigvalsh(0.5 * (inner + inner.T)), 0.0, None)).sum()
    )
    value = float(diff @ diff + np.trace(cov1) + np.trace(cov2) - 2.0 * trace_covmean)
    return max(value, 0.0)


def frechet_distance(a: np.ndarray, b: np.ndarray) -> float:
    """Frechet distance between the sets a (n, T, d) and b (m, T, d), each trajectory
    flattened to a T * d vector (in the data's units squared; divide by FD_UNIT to report)."""
    a, b = _trajectories(a, "a"), _trajectories(b, "b")
    if a.shape[1:] != b.shape[1:]:
        raise ValueError(f"trajectory shapes differ: {a.shape[1:]} vs {b.shape[1:]}")
    return gaussian_frechet(*_gaussian(a), *_gaussian(b))


def frechet_per_dim(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(d,) Frechet distance of each value's T-step sequences separately."""
    a, b = _trajectories(a, "a"), _trajectories(b, "b")
    if a.shape[1:] != b.shape[1:]:
        raise ValueError(f"trajectory shapes differ: {a.shape[1:]} vs {b.shape[1:]}")
    return np.array(
        [frechet_distance(a[..., k : k + 1], b[..., k : k + 1]) for k in range(a.shape[2])]
    )


def temporal_variance(trajs: np.ndarray) -> np.ndarray:
    """(d,) variance over time of each value, averaged over the trajectories (n, T, d)."""
    return _trajectories(trajs, "trajs").var(axis=1).mean(axis=0)
