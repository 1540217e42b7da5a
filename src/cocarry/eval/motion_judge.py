"""A judge of human-likeness grounded in real people: how well the paper's VRNN, which its
authors trained on real human-human demonstrations, forecasts a trajectory's motion.

The score of one trajectory (:func:`motion_error`) is the mean, over the authors' windows of
it (one starting at every frame, 24 steps of 5 frames: :func:`cocarry.models.paper.
trajectory_windows`), of each window's motion error in the deterministic pass
(:meth:`cocarry.models.paper.PaperVRNN.motion_error`): the posterior means over the 6 history
steps, the prior means after, the decoder's output fed back, as the golden tests run it. A
window's motion error is

    sum over the 24 steps of  sum over dx, dy, d cos, d sin of (decoded - observed)^2 / 8,

the part of the authors' per-window reconstruction term (their training loss) that the motion
features contribute; the ego goal and obstacle terms, which dominate that loss and measure
the route's geometry rather than how the table moved, are left out. The units are the model's
own: it standardises nothing, so dx and dy are pixels per 5 frames and the heading terms are
unitless changes of cos and sin (the position terms weigh most, as in the authors' loss).
Why a squared error and not a Gaussian negative log-likelihood: the decoder has no variance
head, so a likelihood would need a variance the model does not give; with a fixed one it is
this number up to a scale and an offset. Why divided by 8: the sum with the ego terms' part
is then exactly the authors' reconstruction, and the numbers read on the same scale as the
reference model's notes. Lower is closer to how real pairs moved. A trajectory shorter than one
window (121 poses) has no score: NaN.

A group of trajectories is summarised by its median, interquartile range and 5-95 % range
(:func:`summarise`). :func:`within_spread` asks whether a group's median lies inside the
reference group's (the human-human demonstrations') 5-95 % range: the central 90 % of the
scores people's own trajectories get. The 5-95 % range rather than the IQR because the groups
are small (a few to a few tens of runs): the median of a small group drawn from the
reference's own distribution often falls outside its IQR by chance, but seldom outside its
5-95 % range, so "outside" means unlike people rather than unlucky (the rates at the group
sizes ``reproduce`` uses: ``docs/experiments.md``). The IQR check is available
(``spread="iqr"``) and stricter.

The median says where a group's centre lies, not whether its runs spread as people's do: a
planner that is smooth most of the time and jerky now and then has its median inside and a
tail outside. :func:`outside_test` asks that second question: the share of the group's runs
outside the reference's range, against the share of people's own runs that lie outside it
(10 % for the 5-95 % range, 50 % for the IQR), by a one-sided binomial test; the runs lie
within people's spread unless more of them lie outside than chance allows at
:data:`OUTSIDE_ALPHA`. Both verdicts are reported.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any, Literal

import numpy as np

from cocarry.data.episode import Episode
from cocarry.models.motion import MotionModel
from cocarry.models.paper import PaperMotionModel, PaperVRNN, trajectory_windows

Spread = Literal["5-95", "iqr"]
SPREADS: dict[Spread, tuple[float, float]] = {"5-95": (5.0, 95.0), "iqr": (25.0, 75.0)}
OUTSIDE_ALPHA = 0.05  # outside_test: the level at which "more runs outside than people's" holds


def judge_model(model: MotionModel | PaperVRNN | None = None) -> PaperVRNN:
    """The network that judges: the shipped paper model when ``model`` is None, else the
    paper network of a :class:`PaperMotionModel` (or the network itself), as its copy
    without subnormal weights (:meth:`PaperVRNN.without_subnormals`: the same scores,
    faster). Any other model is a ``ValueError``: the judge's meaning rests on the weights
    trained on real people."""
    if model is None:
        from cocarry.models.checkpoint import load_model

        model = load_model("paper")
    if isinstance(model, PaperMotionModel):
        return model.paper.without_subnormals()
    if isinstance(model, PaperVRNN):
        return model.without_subnormals()
    raise ValueError(
        f"the motion judge needs the paper's model (load_model('paper')), got "
        f"{type(model).__name__} ({getattr(model, 'meta', {}).get('checkpoint', 'no checkpoint')})"
    )


def motion_error(
    episodes: Sequence[Episode],
    model: MotionModel | PaperVRNN | None = None,
    stride: int = 1,
) -> np.ndarray:
    """(n,) float64: each episode's score (module docstring), in the order given; NaN for an
    episode shorter than one window. ``stride`` > 1 scores only the windows starting at every
    ``stride``-th frame (the authors' windows start at every frame: 1)."""
    net = judge_model(model)
    out = np.full(len(episodes), np.nan)
    for i, ep in enumerate(episodes):
        windows = trajectory_windows(ep.poses, ep.scenario, net.config, stride=stride)
        if len(windows):
            out[i] = float(net.motion_error(windows).mean())
    return out


def summarise(values: Sequence[float] | np.ndarray) -> dict[str, Any]:
    """Summary of a group's scores: ``n`` (scored trajectories), ``n_unscored`` (NaN: too
    short), ``median``, ``mean``, ``q25``, ``q75``, ``p5``, ``p95`` (None when nothing was
    scored)."""
    v = np.asarray(values, dtype=np.float64)
    finite = v[np.isfinite(v)]
    out: dict[str, Any] = {"n": int(len(finite)), "n_unscored": int(len(v) - len(finite))}
    keys = ("median", "mean", "q25", "q75", "p5", "p95")
    if not len(finite):
        return {**out, **dict.fromkeys(keys)}
    q = np.percentile(finite, [50, 25, 75, 5, 95])
    return {
        **out,
        "median": float(q[0]),
        "mean": float(finite.mean()),
        "q25": float(q[1]),
        "q75": float(q[2]),
        "p5": float(q[3]),
        "p95": float(q[4]),
    }


def spread_range(reference: Sequence[float] | np.ndarray, spread: Spread = "5-95") -> tuple:
    """(low, high) percentiles of the reference's scored values for ``spread`` ("5-95" or
    "iqr"); ``ValueError`` when the reference has no scored value or the spread is unknown."""
    if spread not in SPREADS:
        raise ValueError(f"unknown spread {spread!r}; expected one of {list(SPREADS)}")
    ref = np.asarray(reference, dtype=np.float64)
    ref = ref[np.isfinite(ref)]
    if not len(ref):
        raise ValueError("the reference group has no scored trajectory")
    lo, hi = np.percentile(ref, SPREADS[spread])
    return float(lo), float(hi)


def within_spread(
    values: Sequence[float] | np.ndarray,
    reference: Sequence[float] | np.ndarray,
    spread: Spread = "5-95",
) -> bool | None:
    """Whether the median of ``values`` lies inside the reference's ``spread`` range (bounds
    included; module docstring); None when either group has no scored trajectory."""
    scored = _scored_in_range(values, reference, spread)
    if scored is None:
        return None
    v, lo, hi = scored
    return bool(lo <= float(np.median(v)) <= hi)


def _scored_in_range(
    values: Sequence[float] | np.ndarray,
    reference: Sequence[float] | np.ndarray,
    spread: Spread,
) -> tuple[np.ndarray, float, float] | None:
    """(the scored ``values``, low, high of the reference's ``spread`` range), or None when
    either group has no scored trajectory."""
    v = np.asarray(values, dtype=np.float64)
    v = v[np.isfinite(v)]
    ref = np.asarray(reference, dtype=np.float64)
    if not len(v) or not np.isfinite(ref).any():
        return None
    lo, hi = spread_range(ref, spread)
    return v, lo, hi


def outside_test(
    values: Sequence[float] | np.ndarray,
    reference: Sequence[float] | np.ndarray,
    spread: Spread = "5-95",
) -> dict[str, Any] | None:
    """How many of ``values`` lie outside the reference's ``spread`` range (module docstring):
    ``outside`` (their share), ``expected`` (the share of the reference's own distribution
    outside it: 0.1 for "5-95", 0.5 for "iqr"), ``p`` (one-sided binomial p-value of at least
    that many outside, had the group been drawn from the reference) and ``within`` (``p`` >=
    :data:`OUTSIDE_ALPHA`); None when either group has no scored trajectory."""
    from scipy.stats import binomtest  # scipy's import is slow; only this needs it

    scored = _scored_in_range(values, reference, spread)
    if scored is None:
        return None
    v, lo, hi = scored
    n_out = int(((v < lo) | (v > hi)).sum())
    low_q, high_q = SPREADS[spread]
    expected = 1.0 - (high_q - low_q) / 100.0
    p = float(binomtest(n_out, len(v), expected, alternative="greater").pvalue)
    return {
        "outside": n_out / len(v),
        "expected": expected,
        "p": p,
        "within": p >= OUTSIDE_ALPHA,
    }


def judge_groups(
    groups: Mapping[str, Sequence[Episode]],
    reference: str,
    model: MotionModel | PaperVRNN | None = None,
    spread: Spread = "5-95",
) -> dict[str, Any]:
    """Every group scored: ``reference`` (its name, a key of ``groups``), ``spread`` (the rule
    of the verdict), ``reference_range`` ([low, high] of the reference's range for every
    rule of :data:`SPREADS`; None if the reference has no score) and ``groups``: per name the
    :func:`summarise` keys, ``values`` (the per-trajectory scores, NaN as None),
    ``within_reference`` (:func:`within_spread` against the reference under ``spread``),
    ``within_reference_by_spread`` (the same under every rule) and ``runs_outside``
    (:func:`outside_test` under ``spread``); all None for the reference itself."""
    if reference not in groups:
        raise ValueError(f"reference group {reference!r} is not among {list(groups)}")
    if spread not in SPREADS:
        raise ValueError(f"unknown spread {spread!r}; expected one of {list(SPREADS)}")
    net = judge_model(model)
    scores = {name: motion_error(eps, net) for name, eps in groups.items()}
    ref = scores[reference]
    has_ref = bool(np.isfinite(ref).any())
    out: dict[str, Any] = {
        "reference": reference,
        "spread": spread,
        "reference_range": {k: list(spread_range(ref, k)) for k in SPREADS} if has_ref else None,
        "groups": {},
    }
    for name, v in scores.items():
        by_spread = None if name == reference else {k: within_spread(v, ref, k) for k in SPREADS}
        out["groups"][name] = {
            **summarise(v),
            "values": [float(x) if np.isfinite(x) else None for x in v],
            "within_reference": None if by_spread is None else by_spread[spread],
            "within_reference_by_spread": by_spread,
            "runs_outside": None if name == reference else outside_test(v, ref, spread),
        }
    return out
