"""Training windows: fixed-length feature sequences cut from episodes.

A window of T model steps starting at frame s uses the poses s, s + k, ..., s + T k (k the
frame skip) and holds their T step features (:func:`features.step_features`). Starts are every
``stride`` frames (so with a stride that is not a multiple of k, every phase of the skipped
sequence is used); when the stride does not land on the episode's end, one more window is
aligned with it, so the last frames are never lost.

Short episodes: an episode with fewer than T steps (after skipping) gives one window that is
zero-padded to T with ``mask`` 0 on the padding; the loss ignores masked steps and padding only
ever follows the real steps, so it cannot leak into them through the recurrence. Episodes with
fewer than ``min_steps`` steps are dropped and counted in ``dropped``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from cocarry.data.episode import Episode
from cocarry.models import features as feat


@dataclass(frozen=True)
class Windows:
    x: np.ndarray  # (M, T, 8) float32 raw features, 0 on padding
    mask: np.ndarray  # (M, T) float32, 1 on real steps
    episode: np.ndarray  # (M,) index into the episode list
    start: np.ndarray  # (M,) first frame
    dropped: int  # episodes too short to use
    padded: int  # windows shorter than T
    poses: np.ndarray  # (M, T + 1, 3) float32 poses at model steps, the last repeated on padding
    goal: np.ndarray  # (M, 2) float32 goal centre of the window's scene
    obstacles: np.ndarray  # (M, K, 2) float32 obstacle centres, inf where a scene has fewer

    def __len__(self) -> int:
        return len(self.x)


def window_starts(n_frames: int, span: int, stride: int) -> list[int]:
    """Start frames of the full windows covering ``span`` frames in an episode of
    ``n_frames`` poses (``n_frames - 1`` frame steps)."""
    last = n_frames - 1 - span
    if last < 0:
        return []
    starts = list(range(0, last + 1, stride))
    if starts[-1] != last:
        starts.append(last)
    return starts


def cut_windows(
    episodes: Sequence[Episode],
    length: int,
    frame_skip: int = 1,
    stride: int = 10,
    min_steps: int = 2,
) -> Windows:
    """Cut every episode into windows of ``length`` model steps (see the module docstring)."""
    if stride < 1 or length < 1 or frame_skip < 1:
        raise ValueError(
            f"stride, length and frame_skip must be >= 1, got {stride}, {length}, {frame_skip}"
        )
    xs, masks, eps, starts, window_poses = [], [], [], [], []
    dropped = padded = 0
    span = length * frame_skip
    for i, ep in enumerate(episodes):
        poses = ep.poses
        full = window_starts(len(poses), span, stride)
        if full:
            f = feat.step_features(poses, ep.scenario) if frame_skip == 1 else None
            for s in full:
                at_steps = poses[s : s + span + 1 : frame_skip]
                xs.append(
                    f[s : s + length]
                    if f is not None
                    else feat.step_features(at_steps, ep.scenario)
                )
                window_poses.append(at_steps)
                masks.append(np.ones(length))
                eps.append(i)
                starts.append(s)
            continue
        steps = (len(poses) - 1) // frame_skip
        if steps < min_steps:
            dropped += 1
            continue
        at_steps = poses[: steps * frame_skip + 1 : frame_skip]
        x = np.zeros((length, feat.N_FEATURES))
        x[:steps] = feat.step_features(at_steps, ep.scenario)
        m = np.zeros(length)
        m[:steps] = 1.0
        xs.append(x)
        window_poses.append(np.concatenate([at_steps, np.repeat(at_steps[-1:], length - steps, 0)]))
        masks.append(m)
        eps.append(i)
        starts.append(0)
        padded += 1
    k = max((len(e.scenario.obstacles) for e in episodes), default=0)
    obstacles = np.full((len(episodes), k, 2), np.inf)
    for i, ep in enumerate(episodes):
        obstacles[i, : len(ep.scenario.obstacles)] = ep.scenario.obstacles
    goals = np.array([e.scenario.goal for e in episodes], dtype=np.float64).reshape(-1, 2)
    index = np.asarray(eps, dtype=np.int64)
    if not xs:
        return Windows(
            np.zeros((0, length, feat.N_FEATURES), np.float32),
            np.zeros((0, length), np.float32),
            index,
            np.zeros(0, np.int64),
            dropped,
            padded,
            np.zeros((0, length + 1, 3), np.float32),
            np.zeros((0, 2), np.float32),
            np.zeros((0, k, 2), np.float32),
        )
    return Windows(
        x=np.stack(xs).astype(np.float32),
        mask=np.stack(masks).astype(np.float32),
        episode=index,
        start=np.asarray(starts, dtype=np.int64),
        dropped=dropped,
        padded=padded,
        poses=np.stack(window_poses).astype(np.float32),
        goal=goals[index].astype(np.float32),
        obstacles=obstacles[index].astype(np.float32),
    )


def fit_normalization(windows: Windows, residual: bool = True) -> dict[str, np.ndarray]:
    """Standardisation statistics from the real (unmasked) steps: mean and std of the 8
    input features and of the decoder's targets -- the one-step change of the changes
    (``residual``, over consecutive real steps) or the changes themselves."""
    real = windows.mask > 0
    if real.sum() < 3:
        raise ValueError("need at least three real steps to fit the normalisation")
    x = windows.x.astype(np.float64)
    change = x[..., : feat.N_TARGETS]
    targets = np.diff(change, axis=1)[real[:, 1:] & real[:, :-1]] if residual else change[real]
    # a value that never varies in the data (e.g. no obstacles anywhere) is left unscaled
    unit = lambda std: np.where(std > 1e-8, std, 1.0)  # noqa: E731
    return {
        "x_mean": x[real].mean(0),
        "x_std": unit(x[real].std(0)),
        "y_mean": targets.mean(0),
        "y_std": unit(targets.std(0)),
    }
