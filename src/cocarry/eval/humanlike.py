"""A human-likeness score standing in for the paper's Turing test.

The paper asked participants whether their partner was a human or a robot (Sec. IV-D: VRNN
taken for a human 45 % of the time, Dec-RRT 22 %). Without participants we ask a classifier
instead: it learns to tell human-human demonstrations from human-robot runs on the same
maps, from summary features of the motion and the forces, and is scored on episodes it did
not see.

For each planner, a separate L2-regularised logistic regression is trained with stratified
k-fold cross-validation; every episode gets an out-of-fold probability of being human-human.
Reported: the held-out ROC AUC (0.5 = the classifier cannot tell the planner from people,
1.0 = it always can) and the share of the planner's runs it takes for human-human
(probability > 0.5), the counterpart of the paper's "judged human" rate.

Two variants of the judge, two feature sets (:data:`FEATURE_SETS`):

``perceivable``
    What the person at the human end can perceive of the partner during the task. In the
    paper's study that person is the judge, so these are the cues a Turing-test participant
    could use:

    - the table's motion, felt through the handle and seen: ``speed_mean``, ``speed_cv``,
      ``omega_abs_mean``, ``omega_std``, ``path_efficiency``, ``accel_std`` (all from
      ``Episode.states``);
    - the force felt at one's own handle: the interaction force ``(F1 - F2) . (p1 - p2)``,
      the squeeze or stretch along the table, which is equal at both handles
      (``fint_abs_mean``, ``fint_abs_p95``).

    Left out, as not perceivable: the robot end's own actions (``robot_idle``,
    ``robot_jerk``) and the features that combine them with the human's (``concurrent``:
    both pushing at once; ``force_alignment``: the cosine between the two pushes). A person feels
    what those pushes do to the table and to the handle, which the features above already
    measure, never the pushes themselves. Also left out: the human end's own actions
    (``human_idle``, ``human_jerk``). They are the judge's own behaviour, not a perception of
    the partner, and here they describe the simulated person's reaction policy rather than
    anything a participant would report; the ``all`` variant keeps them.
``all``
    All 14 :data:`FEATURES`, the judge this module had before the variants.

Why a planner separates: per variant and feature, the logistic coefficient on standardised
features (mean and sample sd over the folds; positive pushes towards human-human) and the
out-of-fold permutation importance (the drop of the out-of-fold AUC when that feature's
column is permuted inside each held-out fold before the fold's own model scores it, averaged
over seeded repeats). Features come sorted by importance (ties by |coefficient|), and each
planner gets the per-class means of every feature in their own units
(:data:`FEATURE_LABELS`), so the direction is readable. Every random choice (folds,
permutations) flows from ``seed``: same inputs and seed, same numbers. Both variants of a
planner use the same folds.
"""

from __future__ import annotations

import zlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.optimize import minimize
from scipy.stats import rankdata

from cocarry.data.dataset import fluency_flags
from cocarry.data.episode import Episode

FEATURES = (
    "speed_mean",
    "speed_cv",
    "omega_abs_mean",
    "omega_std",
    "path_efficiency",
    "accel_std",
    "robot_idle",
    "human_idle",
    "concurrent",
    "fint_abs_mean",
    "fint_abs_p95",
    "robot_jerk",
    "human_jerk",
    "force_alignment",
)
# Features that need the robot end's own actions.
ROBOT_ONLY = ("robot_idle", "concurrent", "robot_jerk", "force_alignment")
# Features of the human end's own actions (the judge's own behaviour).
_HUMAN_OWN = ("human_idle", "human_jerk")
# The table's motion and the force at one's own handle (see the module docstring): FEATURES
# without the ends' own actions, in FEATURES' order.
PERCEIVABLE = tuple(f for f in FEATURES if f not in ROBOT_ONLY + _HUMAN_OWN)
FEATURE_SETS: dict[str, tuple[str, ...]] = {"perceivable": PERCEIVABLE, "all": FEATURES}
# Feature -> (what it is, for a reader, no "|" so it fits a Markdown table; unit, "" if none).
FEATURE_LABELS: dict[str, tuple[str, str]] = {
    "speed_mean": ("team speed", "px/s"),
    "speed_cv": ("speed variation (sd / mean)", ""),
    "omega_abs_mean": ("mean absolute turn rate", "rad/s"),
    "omega_std": ("turn-rate sd", "rad/s"),
    "path_efficiency": ("path efficiency (straight line / path)", ""),
    "accel_std": ("acceleration sd", "px/s^2"),
    "robot_idle": ("robot idle share", ""),
    "human_idle": ("human idle share", ""),
    "concurrent": ("both-pushing share", ""),
    "fint_abs_mean": ("mean absolute interaction force", "force x px"),
    "fint_abs_p95": ("p95 absolute interaction force", "force x px"),
    "robot_jerk": ("robot action jerk", "per step"),
    "human_jerk": ("human action jerk", "per step"),
    "force_alignment": ("robot-human push alignment (cos)", ""),
}


def episode_features(ep: Episode) -> np.ndarray:
    """Fixed-length description of how the team moved and pushed (see FEATURES)."""
    s, a, dt = ep.states, ep.actions, ep.dt
    speed = np.hypot(s[:, 3], s[:, 4])
    path = np.hypot(*np.diff(s[:, :2], axis=0).T).sum()
    direct = np.hypot(*(s[-1, :2] - s[0, :2]))
    accel = np.diff(speed) / dt if len(speed) > 1 else np.zeros(1)
    flags = fluency_flags(a)
    f = np.abs(ep.interaction_force)
    jerk = lambda x: float(np.abs(np.diff(x, axis=0)).sum(axis=1).mean()) if len(x) > 1 else 0.0  # noqa: E731
    r, h = a[:, :2], a[:, 2:]
    norms = np.linalg.norm(r, axis=1) * np.linalg.norm(h, axis=1)
    both = norms > 1e-9
    align = (
        float(np.mean(np.einsum("ij,ij->i", r[both], h[both]) / norms[both])) if both.any() else 0.0
    )
    return np.array(
        [
            speed.mean(),
            speed.std() / max(speed.mean(), 1e-9),
            np.abs(s[:, 5]).mean(),
            s[:, 5].std(),
            direct / max(path, 1e-9),
            accel.std(),
            flags["robot_idle"].mean(),
            flags["human_idle"].mean(),
            flags["concurrent"].mean(),
            f.mean(),
            np.percentile(f, 95),
            jerk(r),
            jerk(h),
            align,
        ]
    )


def roc_auc(labels: np.ndarray, scores: np.ndarray) -> float:
    """Area under the ROC curve (Mann-Whitney U; ties count half)."""
    labels = np.asarray(labels, bool)
    pos, neg = labels.sum(), (~labels).sum()
    if pos == 0 or neg == 0:
        raise ValueError("AUC needs both classes")
    ranks = rankdata(scores)
    return float((ranks[labels].sum() - pos * (pos + 1) / 2) / (pos * neg))


def _fit_logistic(x: np.ndarray, y: np.ndarray, l2: float) -> np.ndarray:
    xb = np.c_[x, np.ones(len(x))]

    def loss(w: np.ndarray) -> tuple[float, np.ndarray]:
        z = xb @ w
        p = 1 / (1 + np.exp(-z))
        nll = np.sum(np.logaddexp(0, z) - y * z) / len(y) + 0.5 * l2 * np.dot(w[:-1], w[:-1])
        grad = xb.T @ (p - y) / len(y)
        grad[:-1] += l2 * w[:-1]
        return nll, grad

    return minimize(loss, np.zeros(xb.shape[1]), jac=True, method="L-BFGS-B").x


def _stratified_folds(y: np.ndarray, rng: np.random.Generator, folds: int) -> np.ndarray:
    """Fold index of every row, each class dealt round-robin over the folds in random order."""
    fold = np.empty(len(y), dtype=int)
    for label in (0, 1):
        idx = rng.permutation(np.flatnonzero(y == label))
        fold[idx] = np.arange(len(idx)) % folds
    return fold


@dataclass(frozen=True)
class _FoldModel:
    """One fold's classifier: the rows it holds out, its standardisation and its weights
    (coefficients on standardised features, then the intercept)."""

    test: np.ndarray
    mu: np.ndarray
    sd: np.ndarray
    w: np.ndarray

    def prob(self, x: np.ndarray) -> np.ndarray:
        z = np.c_[(x - self.mu) / self.sd, np.ones(len(x))] @ self.w
        return np.asarray(1 / (1 + np.exp(-z)))


def _fit_folds(
    x: np.ndarray, y: np.ndarray, fold: np.ndarray, folds: int, l2: float
) -> list[_FoldModel]:
    models = []
    for k in range(folds):
        train, test = fold != k, fold == k
        if not test.any():
            continue
        mu, sd = x[train].mean(axis=0), x[train].std(axis=0) + 1e-9
        w = _fit_logistic((x[train] - mu) / sd, y[train], l2)
        models.append(_FoldModel(np.flatnonzero(test), mu, sd, w))
    return models


def _held_out(
    models: Sequence[_FoldModel],
    x: np.ndarray,
    permute: int | None = None,
    rng: np.random.Generator | None = None,
) -> np.ndarray:
    """Every row scored by the model of its fold; with ``permute``, that column is first
    shuffled among the rows of each held-out fold (with ``rng``)."""
    prob = np.empty(len(x))
    for m in models:
        xt = x[m.test]
        if permute is not None:
            assert rng is not None
            xt = xt.copy()
            xt[:, permute] = xt[rng.permutation(len(xt)), permute]
        prob[m.test] = m.prob(xt)
    return prob


def out_of_fold_probabilities(
    x: np.ndarray, y: np.ndarray, rng: np.random.Generator, folds: int = 5, l2: float = 0.1
) -> np.ndarray:
    """P(class 1) for every row from a model that never saw that row (stratified k-fold)."""
    fold = _stratified_folds(y, rng, folds)
    return _held_out(_fit_folds(x, y, fold, folds, l2), x)


def _judge(
    x: np.ndarray,
    y: np.ndarray,
    fold: np.ndarray,
    folds: int,
    names: Sequence[str],
    l2: float,
    repeats: int,
    rng: np.random.Generator,
) -> dict[str, Any]:
    """One variant: out-of-fold scores, and per feature its coefficients and importance."""
    models = _fit_folds(x, y, fold, folds, l2)
    prob = _held_out(models, x)
    auc = roc_auc(y, prob)
    coef = np.array([m.w[:-1] for m in models])
    drops = np.array(
        [
            [auc - roc_auc(y, _held_out(models, x, j, rng)) for j in range(len(names))]
            for _ in range(repeats)
        ]
    )
    rows: list[dict[str, Any]] = [
        {
            "feature": name,
            "auc_drop": float(drops[:, j].mean()),
            "auc_drop_sd": float(drops[:, j].std(ddof=1)) if repeats > 1 else 0.0,
            "coef": float(coef[:, j].mean()),
            "coef_sd": float(coef[:, j].std(ddof=1)) if len(coef) > 1 else 0.0,
        }
        for j, name in enumerate(names)
    ]
    order = sorted(range(len(rows)), key=lambda j: (-rows[j]["auc_drop"], -abs(rows[j]["coef"]), j))
    human = y == 1
    return {
        "auc": auc,
        "judged_human_share": float(np.mean(prob[~human] > 0.5)),
        "human_human_recall": float(np.mean(prob[human] > 0.5)),
        "importance": [rows[j] for j in order],
    }


def feature_matrix(episodes: Sequence[Episode]) -> np.ndarray:
    """(N, 14) array, one row of :func:`episode_features` per episode, columns as FEATURES."""
    return np.stack([episode_features(e) for e in episodes])


def planner_stream(name: str) -> int:
    """The spawn key of a planner's random stream: a stable 32-bit hash (CRC-32) of its name."""
    return zlib.crc32(name.encode("utf-8"))


def judge_features(
    human_human: np.ndarray,
    robot_runs: Mapping[str, np.ndarray],
    seed: int = 0,
    folds: int = 5,
    l2: float = 0.1,
    repeats: int = 10,
) -> dict[str, dict[str, Any]]:
    """:func:`human_likeness` on feature rows (columns as :data:`FEATURES`) instead of
    episodes.

    Per planner (its random stream is ``seed`` with :func:`planner_stream` of its name, so a
    planner's numbers do not depend on which other planners are judged beside it):
    ``n_human_human``, ``n_robot``, ``folds`` (k = min(folds, both class sizes), at least 2
    or ValueError), ``variants`` (one entry per :data:`FEATURE_SETS` name: ``auc``,
    ``judged_human_share``, ``human_human_recall`` and ``importance``, the variant's features
    sorted by ``auc_drop`` over ``repeats`` permutations, each with ``auc_drop_sd``, ``coef``
    and ``coef_sd``) and ``feature_means`` (``human_human`` and ``robot``: the mean of every
    feature over that class, in the units of :data:`FEATURE_LABELS`). The ``all`` variant's
    scores equal :func:`out_of_fold_probabilities` with the planner's fold generator.
    """
    hh = np.asarray(human_human, dtype=np.float64)
    if folds < 2:
        raise ValueError(f"human-likeness needs folds >= 2 (one held out), got {folds}")
    out: dict[str, dict[str, Any]] = {}
    for name, runs in robot_runs.items():
        i = planner_stream(name)
        hr = np.asarray(runs, dtype=np.float64)
        x = np.r_[hh, hr]
        y = np.r_[np.ones(len(hh)), np.zeros(len(hr))]
        k = int(min(folds, len(hh), len(hr)))
        if k < 2:
            raise ValueError(f"human-likeness of {name!r} needs >= 2 episodes of each kind")
        fold = _stratified_folds(
            y, np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(i,))), k
        )
        variants = {}
        for v, (variant, names) in enumerate(FEATURE_SETS.items()):
            cols = [FEATURES.index(f) for f in names]
            rng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(i, 1 + v)))
            variants[variant] = _judge(x[:, cols], y, fold, k, names, l2, repeats, rng)
        out[name] = {
            "n_human_human": int(len(hh)),
            "n_robot": int(len(hr)),
            "folds": k,
            "variants": variants,
            "feature_means": {
                "human_human": dict(zip(FEATURES, map(float, hh.mean(axis=0)), strict=True)),
                "robot": dict(zip(FEATURES, map(float, hr.mean(axis=0)), strict=True)),
            },
        }
    return out


def human_likeness(
    human_human: Sequence[Episode],
    robot_runs: Mapping[str, Sequence[Episode]],
    seed: int = 0,
    folds: int = 5,
    repeats: int = 10,
) -> dict[str, dict[str, Any]]:
    """Per planner, both variants of the judge (``perceivable`` and ``all``) telling its runs
    from the human-human demonstrations, and why (see the module docstring; the result is
    laid out as in :func:`judge_features`)."""
    return judge_features(
        feature_matrix(human_human),
        {name: feature_matrix(runs) for name, runs in robot_runs.items()},
        seed=seed,
        folds=folds,
        repeats=repeats,
    )
