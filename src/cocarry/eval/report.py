"""The report of ``cocarry reproduce``: Markdown tables beside the paper's numbers, figures
(PNG) and one GIF per planner."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from cocarry.data.episode import Episode, load_episode
from cocarry.eval.figures import FuturesPanel, draw_map, futures_figure, plt, save_figure
from cocarry.eval.humanlike import FEATURE_LABELS
from cocarry.eval.reproduce import LIKENESS_KEYS
from cocarry.io.atomic import atomic_write_text

# The paper's numbers (its three tables, Sec. IV-C and IV-D), keyed like the metrics.
PAPER_TABLE1 = {
    "Centralized RRT": {"l2": 952.41, "fd": 1325.63, "x": 295.88, "y": 37.81, "theta": 1.47},
    "VRNN": {"l2": 751.02, "fd": 892.19, "x": 991.01, "y": 97.74, "theta": 1.59},
}
PAPER_TASK = {
    ("holdout", "Dec-RRT"): (68.00, 18.71, 3.38),
    ("holdout", "VRNN"): (76.00, 17.27, 4.29),
    ("unseen", "Dec-RRT"): (24.00, 20.59, 4.86),
    ("unseen", "VRNN"): (62.67, 16.29, 3.66),
}
PAPER_TRAJECTORIES = {
    "Dec-RRT": {
        "l2": 343.02,
        "fd_x": 243.13,
        "fd_y": 65.46,
        "fd_theta": 1.75,
        "x": 758.00,
        "y": 86.33,
        "theta": 0.56,
    },
    "VRNN": {
        "l2": 388.78,
        "fd_x": 106.40,
        "fd_y": 113.93,
        "fd_theta": 0.73,
        "x": 1100.27,
        "y": 99.78,
        "theta": 1.53,
    },
    "ground truth": {"x": 1218.11, "y": 221.55, "theta": 1.92},
}
PAPER_TURING = {"VRNN": 45.0, "Dec-RRT": 22.0}
CO_POLICIES = ("Diffusion", "Diffusion-H", "BC")  # report labels of the joint co-policies
COLORS = {
    "VRNN": "tab:blue",
    "VRNN-paper": "tab:cyan",
    "Dec-RRT": "tab:red",
    "Diffusion": "tab:green",
    "Diffusion-H": "tab:olive",
    "BC": "tab:purple",
    "VRNN-person": "navy",
    "Dec-RRT-hesitating": "darkorange",
}


def paper_row(planner: str) -> str:
    """The paper's row for one of the report's planners: every VRNN variant is compared with the
    paper's VRNN (its numbers come from the paper's own model), every centralized RRT with its
    centralized RRT."""
    for base in ("VRNN", "Centralized RRT", "Dec-RRT"):
        if planner.startswith(base):
            return base
    return planner


def _f(value: Any, digits: int = 2) -> str:
    return "n/a" if value is None else f"{value:.{digits}f}"


def _vs(value: str, paper: Any) -> str:
    """``value`` with the paper's number in parentheses, or alone for a planner the paper did
    not measure (``paper`` None)."""
    return value if paper is None else f"{value} ({paper})"


def _table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


def _table1(metrics: dict) -> str:
    rows = []
    for key, s in metrics["table1_plans"].items():
        maps, planner = key.split("/")
        p = PAPER_TABLE1.get(paper_row(planner), {})
        v = s["variance"]
        rows.append(
            [
                maps,
                planner,
                _vs(_f(s["l2"]), p.get("l2")),
                _vs(_f(s["fd_1e3"]), p.get("fd")),
                _vs(_f(v["x"]), p.get("x")),
                _vs(_f(v["y"]), p.get("y")),
                _vs(_f(v["theta"]), p.get("theta")),
            ]
        )
    return _table(
        [
            "maps",
            "planner",
            "L2 (paper)",
            "FD 10^3 (paper)",
            "Var x (paper)",
            "Var y (paper)",
            "Var theta (paper)",
        ],
        rows,
    )


def _policy_step(metrics: dict) -> str:
    """The co-policies' frame step in Table I (from their cells), or "n/a"."""
    steps = {
        s["frame_step"]
        for key, s in metrics["table1_plans"].items()
        if key.split("/")[1] in CO_POLICIES
    }
    return ", ".join(str(k) for k in sorted(steps)) or "n/a"


def _copolicy_sizes(metrics: dict) -> str:
    st = metrics["settings"]
    return (
        f"{st['copolicy_plan_samples']} samples and a start every {st['copolicy_start_every']} "
        f"frames, against {st['plan_samples']} and {st['plan_start_every']} for the others"
    )


def _table3(metrics: dict) -> str:
    rows = []
    for key, s in metrics["table3_task"].items():
        maps, planner, human = key.split("/")
        p = PAPER_TASK.get((maps, paper_row(planner)))
        t = (
            "n/a"
            if s["completion_time_mean_s"] is None
            else f"{s['completion_time_mean_s']:.2f} +/- {s['completion_time_std_s']:.2f}"
        )
        out = s["outcomes"]
        rows.append(
            [
                maps,
                planner,
                human,
                str(s["episodes"]),
                _vs(f"{100 * s['success_rate']:.2f} %", p and f"{p[0]:.2f} %"),
                _vs(t, p and f"{p[1]} +/- {p[2]}"),
                f"{out['obstacle']}/{out['wall']}/{out['timeout']}",
                _f(s["interaction_force_mean_abs"]["mean"], 0),
                _f(s["fluency"].get("concurrent")),
            ]
        )
    return _table(
        [
            "maps",
            "planner",
            "human partner",
            "episodes",
            "success (paper, real people)",
            "time s (paper)",
            "obstacle/wall/timeout",
            "mean abs f_int",
            "concurrent share",
        ],
        rows,
    )


def _table2(metrics: dict) -> str:
    rows, truth_var = [], None
    for key, s in metrics["table2_trajectories"].items():
        maps, planner, human = key.split("/")
        p = PAPER_TRAJECTORIES.get(paper_row(planner), {})
        fd, v = s["fd_1e3_per_dim"], s["variance"]
        rows.append(
            [
                maps,
                planner,
                human,
                _vs(_f(s["l2"]), p.get("l2")),
                _vs(_f(fd["x"]), p.get("fd_x")),
                _vs(_f(fd["y"]), p.get("fd_y")),
                _vs(_f(fd["theta"]), p.get("fd_theta")),
                _vs(_f(v["x"]), p.get("x")),
                _vs(_f(v["y"]), p.get("y")),
                _vs(_f(v["theta"]), p.get("theta")),
            ]
        )
        if maps == "unseen":
            truth_var = s["variance_truth"]
    if truth_var is not None:
        g = PAPER_TRAJECTORIES["ground truth"]
        rows.append(
            [
                "unseen",
                "ground truth",
                "-",
                "-",
                "-",
                "-",
                "-",
                f"{_f(truth_var['x'])} ({g['x']})",
                f"{_f(truth_var['y'])} ({g['y']})",
                f"{_f(truth_var['theta'])} ({g['theta']})",
            ]
        )
    return _table(
        [
            "maps",
            "planner",
            "human partner",
            "L2 (paper)",
            "FD x (paper)",
            "FD y (paper)",
            "FD theta (paper)",
            "Var x (paper)",
            "Var y (paper)",
            "Var theta (paper)",
        ],
        rows,
    )


def _turing(metrics: dict, key: str = "human_likeness") -> str:
    rows = []
    for planner, s in metrics.get(key, {}).items():
        paper = PAPER_TURING.get(paper_row(planner))
        for variant, v in s["variants"].items():
            rows.append(
                [
                    planner,
                    variant,
                    f"{v['auc']:.3f}",
                    f"{100 * v['judged_human_share']:.1f} %",
                    f"{100 * v['human_human_recall']:.1f} %",
                    "-" if paper is None else f"{paper:.0f} %",
                    str(s["n_robot"]),
                    str(s["n_human_human"]),
                ]
            )
    return _table(
        [
            "planner",
            "judge sees",
            "held-out AUC (0.5 = indistinguishable)",
            "taken for human-human",
            "human-human recall",
            "paper: judged human by people",
            "robot runs",
            "human-human demos",
        ],
        rows,
    )


def _num(value: float) -> str:
    return f"{value:,.0f}" if abs(value) >= 100 else f"{value:.3g}"


def _turing_features(metrics: dict, top: int = 3) -> str:
    """The features whose permutation costs each judge most AUC, with their direction."""
    rows = []
    for planner, s in metrics["human_likeness"].items():
        means = s["feature_means"]
        for variant, v in s["variants"].items():
            for f in v["importance"][:top]:
                name = f["feature"]
                label, unit = FEATURE_LABELS[name]
                rows.append(
                    [
                        planner,
                        variant,
                        f"{label} (`{name}`)",
                        f"{f['auc_drop']:.3f} +/- {f['auc_drop_sd']:.3f}",
                        f"{f['coef']:+.2f} +/- {f['coef_sd']:.2f}",
                        f"{planner} {_num(means['robot'][name])} vs human pairs "
                        f"{_num(means['human_human'][name])} {unit}".rstrip(),
                    ]
                )
    return _table(
        [
            "planner",
            "judge sees",
            "feature",
            "AUC drop when permuted",
            "coefficient (+ = human-like)",
            "means",
        ],
        rows,
    )


def _classifier_auc(metrics: dict, group: str) -> str:
    """The human-likeness classifier's AUC for a planner (each judge variant's, if it has
    variants), "-" for a group the classifier does not judge."""
    s = metrics.get("human_likeness", {}).get(group)
    if not s:
        return "-"
    if "variants" in s:
        return ", ".join(f"{k} {v['auc']:.3f}" for k, v in s["variants"].items())
    return f"{s['auc']:.3f}"


MOTION_SPREADS = {"5-95": "5-95 %", "iqr": "IQR"}  # motion_judge spread -> column label


def _runs_outside(test: dict | None, is_reference: bool) -> str:
    """A group's :func:`~cocarry.eval.motion_judge.outside_test` as a table cell."""
    if is_reference:
        return "reference"
    if not test:
        return "n/a"
    verdict = "yes" if test["within"] else "no"
    return (
        f"{100 * test['outside']:.1f} % of runs (people: {100 * test['expected']:.0f} %, "
        f"p {test['p']:.3f}): {verdict}"
    )


def _motion_judge(metrics: dict) -> str:
    judge = metrics["motion_judge"]
    ref, verdict = judge["reference"], judge["spread"]
    rows = []
    for name, g in judge["groups"].items():
        by_spread = g["within_reference_by_spread"] or {}
        rows.append(
            [
                name,
                str(g["n"]) + (f" (+{g['n_unscored']} too short)" if g["n_unscored"] else ""),
                _f(g["median"], 1),
                f"{_f(g['q25'], 1)}-{_f(g['q75'], 1)}",
                f"{_f(g['p5'], 1)}-{_f(g['p95'], 1)}",
                *(
                    "reference"
                    if name == ref
                    else {True: "yes", False: "no", None: "n/a"}[by_spread.get(k)]
                    for k in MOTION_SPREADS
                ),
                _runs_outside(g.get("runs_outside"), name == ref),
                _classifier_auc(metrics, name),
            ]
        )
    return _table(
        [
            "trajectories",
            "n",
            "median",
            "IQR",
            "5-95 %",
            *(
                f"median within {ref} {label}" + (" (the verdict)" if k == verdict else "")
                for k, label in MOTION_SPREADS.items()
            ),
            f"runs outside {ref} {MOTION_SPREADS[verdict]} (binomial p): within its spread",
            "classifier AUC",
        ],
        rows,
    )


def motion_figure(metrics: dict, path: Path) -> None:
    """Per-trajectory motion error per group, the reference's ranges shaded."""
    from cocarry.eval.figures import motion_error_figure

    judge = metrics["motion_judge"]
    groups = {k: g["values"] for k, g in judge["groups"].items()}
    ranges = judge["reference_range"] or {}
    save_figure(
        motion_error_figure(
            groups,
            judge["reference"],
            {MOTION_SPREADS.get(k, k): r for k, r in ranges.items()},
        ),
        str(path),
    )


# ----------------------------------------------------------------------------- figures


def _sim_cells(cells: list[dict]) -> list[dict]:
    return [c for c in cells if c["human"] == "simulated"]


def trajectories_figure(cells: list[dict], path: Path) -> None:
    """Paths of each planner's runs with simulated people, one panel per map set."""
    groups: dict[str, list[dict]] = {}
    for c in _sim_cells(cells):
        groups.setdefault(c["maps"], []).append(c)
    fig, axes = plt.subplots(1, len(groups), figsize=(6 * len(groups), 3.3), squeeze=False)
    for ax, (maps, group) in zip(axes.flat, groups.items(), strict=True):
        first = load_episode(group[0]["results"][0]["episode"])
        draw_map(ax, first.scenario)
        for c in group:
            for i, r in enumerate(c["results"]):
                ep = load_episode(r["episode"])
                ax.plot(
                    ep.poses[:, 0],
                    ep.poses[:, 1],
                    color=COLORS.get(c["planner"], "k"),
                    lw=0.9,
                    alpha=0.7,
                    ls="-" if ep.success else ":",
                    label=c["planner"] if i == 0 else None,
                )
        ax.set_title(
            f"{maps} maps: all runs (obstacles/goal of the first run shown; dotted = failed)",
            fontsize=8,
        )
        ax.legend(fontsize=8, loc="lower left")
    fig.tight_layout()
    save_figure(fig, str(path))


def forces_figure(cells: list[dict], path: Path, examples: int = 3) -> None:
    """Interaction forces scaled by the min and max over all trials (the paper's Fig. 7) along a
    few trajectories, and their distribution per planner."""
    runs: dict[str, list[Episode]] = {}
    for c in _sim_cells(cells):
        runs.setdefault(c["planner"], []).extend(load_episode(r["episode"]) for r in c["results"])
    allf = np.concatenate([e.interaction_force for eps in runs.values() for e in eps])
    lo, hi = float(allf.min()), float(allf.max())
    scale = lambda f: 2 * (f - lo) / max(hi - lo, 1e-9) - 1  # noqa: E731  [-1, 1], 0 = no dissent in the middle
    fig, axes = plt.subplots(1, examples + 1, figsize=(4 * (examples + 1), 3), squeeze=False)
    for k in range(examples):
        ax = axes[0, k]
        for planner, eps in runs.items():
            if k < len(eps):
                e = eps[k]
                ax.plot(
                    np.arange(e.n_steps) * e.dt,
                    scale(e.interaction_force),
                    color=COLORS.get(planner),
                    lw=0.8,
                    label=planner,
                )
        ax.set_xlabel("time (s)")
        ax.set_ylabel("scaled interaction force")
        ax.set_title(f"trial {k + 1}", fontsize=8)
        ax.legend(fontsize=7)
    ax = axes[0, -1]
    data = [np.abs(np.concatenate([e.interaction_force for e in eps])) for eps in runs.values()]
    ax.violinplot(data, showmedians=True)
    ax.set_xticks(range(1, len(runs) + 1), list(runs))
    ax.set_ylabel("|f_int| per step")
    ax.set_title("distribution over all steps", fontsize=8)
    fig.tight_layout()
    save_figure(fig, str(path))


def _paper_task(key: str) -> tuple[float, float, float]:
    """The paper's (success %, time, time sd) of a Table III cell; NaN (no bar) for a planner
    the paper did not measure."""
    maps, planner = key.split("/")[:2]
    return PAPER_TASK.get((maps, paper_row(planner)), (np.nan, np.nan, np.nan))


def task_figure(metrics: dict, path: Path) -> None:
    """Success rate and completion time per cell, beside the paper's (real people)."""
    keys = list(metrics["table3_task"])
    s = metrics["table3_task"]
    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 3.4))
    x = np.arange(len(keys))
    a.bar(
        x - 0.2, [100 * s[k]["success_rate"] for k in keys], 0.4, label="cocarry (simulated people)"
    )
    a.bar(
        x + 0.2,
        [_paper_task(k)[0] for k in keys],
        0.4,
        label="paper (real people)",
        alpha=0.6,
    )
    a.set_ylabel("success %")
    b.bar(
        x - 0.2,
        [s[k]["completion_time_mean_s"] or 0 for k in keys],
        0.4,
        yerr=[s[k]["completion_time_std_s"] or 0 for k in keys],
    )
    b.bar(x + 0.2, [_paper_task(k)[1] for k in keys], 0.4, alpha=0.6)
    b.set_ylabel("time to completion (s)")
    for ax in (a, b):
        ax.set_xticks(x, [k.replace("/", "\n") for k in keys], fontsize=7)
    a.legend(fontsize=7)
    fig.tight_layout()
    save_figure(fig, str(path))


def likeness_axes(ax: plt.Axes, points: dict[str, tuple[float, float]], title: str) -> None:
    """One panel of success (%) against the perceivable judge's AUC: a labelled point per
    planner or group (``points``: name -> (AUC, success %)), 0.5 (indistinguishable) dotted."""
    for i, (name, (auc, success)) in enumerate(points.items()):
        ax.scatter(auc, success, color=COLORS.get(name, f"C{i % 10}"), s=40, zorder=3)
        ax.annotate(name, (auc, success), fontsize=7, xytext=(4, 3), textcoords="offset points")
    ax.axvline(0.5, color="gray", ls=":", lw=1)
    ax.set_xlim(0.4, 1.02)
    ax.set_ylim(0, 105)
    ax.set_xlabel("perceivable-feature AUC against human pairs (0.5 = indistinguishable)")
    ax.set_title(title, fontsize=9)


def likeness_figure(metrics: dict, path: Path) -> None:
    """Success (both splits' cells pooled) against the perceivable judge's AUC, one point per
    planner and setting, one panel per family of simulated people: the trade-off between
    reaching the goal and moving like a person."""
    fig, axes = plt.subplots(1, len(LIKENESS_KEYS), figsize=(11, 4), sharey=True)
    for ax, (human, key) in zip(axes, LIKENESS_KEYS.items(), strict=True):
        points = {}
        for planner, s in metrics.get(key, {}).items():
            cells = [
                c for k, c in metrics["table3_task"].items() if k.split("/")[1:] == [planner, human]
            ]
            episodes = sum(c["episodes"] for c in cells)
            if episodes:
                success = 100 * sum(c["success_rate"] * c["episodes"] for c in cells) / episodes
                points[planner] = (s["variants"]["perceivable"]["auc"], success)
        likeness_axes(ax, points, f"with {human} people")
    axes[0].set_ylabel("success % (holdout and unseen)")
    fig.tight_layout()
    save_figure(fig, str(path))


def likeness_runs_figure(result: dict, path: Path) -> None:
    """``cocarry eval likeness``'s figure: each group's success against its perceivable AUC
    (:func:`cocarry.eval.judge_runs.judge_runs`'s result)."""
    points = {
        name: (s["variants"]["perceivable"]["auc"], 100 * result["groups"][name]["success_rate"])
        for name, s in result["human_likeness"].items()
    }
    fig, ax = plt.subplots(figsize=(6, 4))
    likeness_axes(ax, points, f"against {result['reference']['source']}")
    ax.set_ylabel("success %")
    fig.tight_layout()
    save_figure(fig, str(path))


def likeness_markdown(result: dict) -> str:
    """``cocarry eval likeness``'s report as Markdown: the groups, both judges' AUCs, the
    features that give each group away and, if it was run, the motion judge."""
    ref = result["reference"]
    groups = _table(
        ["group", "episodes", "success", "classifier AUC"],
        [
            [name, str(g["episodes"]), f"{100 * g['success_rate']:.1f} %"]
            + [_classifier_auc(result, name)]
            for name, g in result["groups"].items()
        ],
    )
    parts = [
        f"Reference: {ref['episodes']} human-human episodes, {ref['source']}. Classifier: "
        f"seed {result['seed']}, {result['folds']} folds, {result['repeats']} permutation "
        "repeats (out-of-fold AUC; 0.5 = indistinguishable).",
        groups,
        _turing(result),
        "What gives each group away (permutation importance, top 3 per judge):",
        _turing_features(result),
    ]
    if "motion_judge" in result:
        parts += ["Motion under the paper's model of real people (lower = closer):"]
        parts += [_motion_judge(result)]
    return "\n\n".join(parts) + "\n"


def planner_gifs(cells: list[dict], out: Path) -> dict[str, str]:
    """One GIF per planner: its first successful run with a simulated person (else its first
    run), the chosen plan drawn on every frame."""
    from cocarry.sim import render

    gifs = {}
    for c in _sim_cells(cells):
        if c["planner"] in gifs:
            continue
        eps = [load_episode(r["episode"]) for r in c["results"]]
        ep = next((e for e in eps if e.success), eps[0])
        overlays = None
        if ep.plans is not None:
            overlays = [
                render.Overlays(chosen=None if np.isnan(p).all() else p) for p in ep.plans
            ] + [None]
        path = out / f"episode_{c['planner'].lower().replace('-', '_')}.gif"
        render.render_episode_gif(ep.scenario, ep.all_states, path, overlays=overlays)
        gifs[c["planner"]] = path.name
    return gifs


def write_reproduce_report(
    out: Path, metrics: dict, cells: list[dict], panels: Sequence[FuturesPanel], data_dir: Path
) -> None:
    """Write ``out/report.md`` and the figures under ``out/figures/`` for the metrics of one
    ``cocarry reproduce`` run (``metrics`` gains their ``figures`` paths)."""
    figs = out / "figures"
    figs.mkdir(exist_ok=True)
    if panels:
        save_figure(futures_figure(list(panels)), str(figs / "plans_vs_ground_truth.png"))
    trajectories_figure(cells, figs / "trajectories.png")
    forces_figure(cells, figs / "interaction_forces.png")
    task_figure(metrics, figs / "success_time.png")
    motion_figure(metrics, figs / "motion_error.png")
    likeness_figure(metrics, figs / "success_vs_likeness.png")
    gifs = planner_gifs(cells, figs)
    metrics["figures"] = {
        "plans": "figures/plans_vs_ground_truth.png",
        "trajectories": "figures/trajectories.png",
        "forces": "figures/interaction_forces.png",
        "task": "figures/success_time.png",
        "motion": "figures/motion_error.png",
        "likeness": "figures/success_vs_likeness.png",
        "gifs": {k: f"figures/{v}" for k, v in gifs.items()},
    }
    v = metrics["versions"]
    ds = metrics["dataset"]
    quick = " (quick run: tiny sizes, numbers are only a smoke test)"
    versions = (
        f"cocarry {v['cocarry']}, Python {v['python']}, numpy {v['numpy']}, torch {v['torch']}, "
        f"gymnasium {v['gymnasium']}"
    )
    text = f"""# cocarry reproduce: It Takes Two, on this install

Seed {metrics["seed"]}{quick if metrics["settings"]["quick"] else ""}.
{versions};
{metrics["machine"]["platform"]}, {metrics["machine"]["cpus"]} CPUs. Model: `{metrics["model"]}`.
Dataset: `{ds["dir"]}` {ds["counts"]}; the simulated dyads' own success rate while building it:
{_f(100 * (ds["dyads"] or {}).get("success_rate", float("nan")), 1)} %.

**What differs from the paper.** The paper's human partners and demonstrators were real people;
here they are cocarry's simulated people (`cocarry.partners.person`), and the human-human
demonstrations are synthetic. The human-in-the-loop partners are strangers drawn from the same
population, never one of the training pairs. Paper numbers are in parentheses. The Turing test is
replaced by a classifier's held-out judgement. `Diffusion`, `Diffusion-H` and `BC` are not the
paper's: they are the Diffusion Co-Policy (Ng, Liu and Kennedy, 2023), its form that also sees
the human's forces, and its behaviour-cloning baseline, trained on the same synthetic
demonstrations (`cocarry.models.copolicy`); their rows have no paper numbers.

## Table I: plans against ground truth (no human in the loop)

The co-policies predict both ends' forces, not poses. Their plans are the poses of the table
when the policy carries it alone, in closed loop through the simulator, from each start (a fresh
plan every policy step of {_policy_step(metrics)} frames, its first action applied), scored at
that step beside a centralized RRT at the same step, over fewer samples and start times
({_copolicy_sizes(metrics)}).

{_table1(metrics)}

![plans](figures/plans_vs_ground_truth.png)

## Table II: human-in-the-loop trajectories against ground truth

Trajectories are resampled to 60 moments of their own duration before comparison (runs and
demonstrations differ in length); L2 is summed over those moments.

{_table2(metrics)}

![trajectories](figures/trajectories.png)

## Table III: task success with a human partner

Planners on the offline clock (`vrnn-offline`, `rrt-offline` with validity-check caps, and the
co-policies' `diffusion-offline`, `diffusion-h-offline`, `bc-offline`: each action waited for,
so the numbers are reproducible). What a person playing meets is the
real-time clock: `benchmarks/bench_realtime.py` measures it, under load. The co-policies plan
10 times a second, so their cells hold only the first
{metrics["settings"]["copolicy_episodes_per_cell"]} scenarios of the others'.

{_table3(metrics)}

![task](figures/success_time.png)

## Human-likeness (standing in for the Turing test)

A logistic classifier, trained on summary features of motion and forces, tells human-human
demonstrations from each planner's runs with a simulated person; scores are out-of-fold. Two
judges: `perceivable` sees only what the person at the human end can perceive (the table's
motion and the interaction force at their handle), `all` also sees both ends' own actions
(idling, jerk, push alignment), which no partner feels directly. The paper's column is the share
of trials in which real participants took the planner for a human.

{_turing(metrics)}

The same judge and demonstrations, each planner's runs with the `paper-human` family instead
(those people move differently from the demonstrators themselves, straighter and with less
squeeze, so every planner is easier to tell apart here; compare planners within a family):

{_turing(metrics, LIKENESS_KEYS["paper-human"])}

Success against human-likeness, per family: up and to the left is a planner that reaches the
goal and moves like a person.

![success vs likeness](figures/success_vs_likeness.png)

Why it tells them apart: the top features of each judge by permutation importance (the drop in
held-out AUC when the feature is shuffled within each held-out fold, mean +/- sd over repeats),
the standardised coefficient (mean +/- sd over folds) and the two classes' means. Every feature's
numbers are in `metrics.json` under `human_likeness`.

{_turing_features(metrics)}

## Motion under the paper's model

How well the paper's VRNN, trained by its authors on real human-human demonstrations, forecasts
each trajectory's motion (`cocarry.eval.motion_judge`; the same judge whichever model the VRNN
planner uses): per trajectory, the mean over its windows (one at every frame, 24 steps of 5
frames) of the deterministic pass's squared error on dx, dy, d cos and d sin, summed over the
steps and divided by the 8 features (the motion part of the authors' reconstruction loss; the
goal and obstacle terms, which measure route geometry, left out). Lower is closer to how real
pairs moved. Human-human: the demonstrations of the test splits; each planner: its Table III
runs with simulated people on the same scenarios. The verdict: a group is within the
human-human spread when its median lies inside the demonstrations' 5-95 % range (a small group
of people's own trajectories seldom misses it by chance); the stricter IQR check is beside it.
The median says where a group's centre lies; whether its runs spread as people's do is the
next column: the share of its runs outside that range, against the 10 % of people's own, by a
one-sided binomial test (within the spread unless more lie outside than chance allows at 5 %).

{_motion_judge(metrics)}

![motion error](figures/motion_error.png)

## Interaction forces

Scaled by the min and max over all trials, as in the paper's Fig. 7.

![forces](figures/interaction_forces.png)

## Episodes

{chr(10).join(f"- {k}: ![{k}](figures/{g})" for k, g in gifs.items())}

## Time taken

{_table(["part", "seconds"], [[k, f"{t:.1f}"] for k, t in metrics.get("timings_s", {}).items()])}
"""
    atomic_write_text(out / "report.md", text)
