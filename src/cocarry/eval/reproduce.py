"""``cocarry reproduce``: the paper's experiments end to end on the embedded default.

Steps (each timed, each writing JSON under ``OUT``):

1. the default synthetic dataset (built, or resumed, in ``--data``; ``OUT/dataset`` by default),
2. the motion model: the checkpoint shipped with cocarry, or one trained now (``--train``:
   the ``fast`` preset of :mod:`cocarry.models.training_config`, meant to take at most 10
   minutes on 2 cores, then fine-tuned on its free-running error with the ``rollout`` preset
   and on the energy score of two free runs with the ``energy`` preset, about 7 minutes more,
   as the shipped model was),
3. Table I: plans against ground truth (no human in the loop), centralized RRT vs VRNN (the
   shipped model, and the paper's own model as ``VRNN-paper``, each beside an RRT scored at
   its frame step) vs the joint co-policies (``Diffusion``, ``Diffusion-H`` and ``BC``, the
   shipped checkpoints of :mod:`cocarry.models.copolicy`, rolled in closed loop and scored at
   their policy step beside an RRT at that step), on the ``test_holdout`` and ``unseen_map``
   splits (:mod:`cocarry.eval.plans`),
4. Table III: success rate and time to completion with a human partner, Dec-RRT vs VRNN and
   VRNN-paper (the paper's planner, pushing at full strength: ``pace=lead``) vs the
   co-policies (``diffusion-offline``, ``diffusion-h-offline``, ``bc-offline``) vs the
   human-like settings of the paper's planners (``VRNN-person``: ``pace=person``, the
   planner's default; ``Dec-RRT-hesitating``: ``hesitate=true``), on the holdout and unseen
   demonstrations' scenarios, with two families of simulated people (``sim-human``:
   strangers, never in the training pairs; ``paper-human``: intent from the paper's model of
   real people) and with data playback of the demonstrators' human-side actions,
5. Table II: those human-in-the-loop trajectories against the ground-truth demonstrations,
6. a human-likeness score standing in for the Turing test (:mod:`cocarry.eval.humanlike`)
   of each planner's runs with either family of simulated people, and the motion error under
   the paper's model of real people (:mod:`cocarry.eval.motion_judge`) for the test splits'
   demonstrations and each planner's runs with simulated people,
7. interaction forces along trajectories and their distribution per planner,

then ``report.md`` with figures and GIFs (:mod:`cocarry.eval.report`) and ``metrics.json``.

Reproducibility: every random choice flows from ``--seed``. The planners run in their
deterministic modes (``vrnn-offline``, the co-policies' ``-offline`` forms; Dec-RRT with
validity-check caps instead of wall-clock budgets, a cap of about one 30 Hz frame of search per
replan), so two runs with the same seed give the same numbers on any machine.
"""

from __future__ import annotations

import json
import platform
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from cocarry import __version__
from cocarry.data.build import build_dataset
from cocarry.data.dataset import load_split
from cocarry.data.episode import Episode, load_episode
from cocarry.eval.episode_metrics import aggregate, trajectory_comparison
from cocarry.eval.humanlike import human_likeness
from cocarry.eval.judge_runs import JUDGE_SPLITS
from cocarry.eval.scenarios import SPLIT_ALIASES, resolve_scenarios
from cocarry.eval.sweep import Task, run_sweep, tasks_for
from cocarry.io.atomic import atomic_write_text

if TYPE_CHECKING:  # imported where used: they load matplotlib and torch
    from cocarry.eval.figures import FuturesPanel
    from cocarry.eval.plans import PlanSource
    from cocarry.models.motion import MotionModel

# Report label -> dataset split; a Table III cell is
# `cocarry eval teams --maps data:LABEL --data DATA`.
SPLITS = dict(SPLIT_ALIASES)
# Deterministic planner settings (see the module docstring).
PLANNERS = {
    "Dec-RRT": "rrt-offline?max_checks=2000&initial_max_checks=60000"
    "&budget=60&initial_budget=60&replan_every=5",
    # the paper's planner pushes at full strength towards its waypoint (`pace=lead`; the
    # planner's default is the human-like `pace=person`, reported as VRNN-person below)
    "VRNN": "vrnn-offline?pace=lead",
    # the paper's own model, trained on real people (`model=paper`, cocarry.models.paper)
    "VRNN-paper": "vrnn-offline?pace=lead&model=paper",
    # the joint co-policies (cocarry.planners.copolicy), their shipped checkpoints
    "Diffusion": "diffusion-offline",
    "Diffusion-H": "diffusion-h-offline",
    "BC": "bc-offline",
}
# The paper's planners with a person's timing and, for the VRNN, strength (issue 22): the
# behaviour the study protocol's conditions use (cocarry/studies/turing.yaml).
HUMANLIKE = {
    "VRNN-person": "vrnn-offline?pace=person",
    "Dec-RRT-hesitating": PLANNERS["Dec-RRT"] + "&hesitate=true",
}
PLANNERS.update(HUMANLIKE)
# Planners on the shipped model, which --model / --train replace (VRNN-paper keeps its own).
SHIPPED_VRNN = ("VRNN", "VRNN-person")
# Table I's co-policy sources: report label -> checkpoint (cocarry.models.copolicy.load_policy).
COPOLICIES = {"Diffusion": "diffusion", "Diffusion-H": "diffusion-h", "BC": "bc"}
# Report label of a human partner -> its spec (None: playback of each scenario's demonstration).
# Two families of simulated people, so no number rests on one: cocarry's own (`sim-human`) and
# one whose intent comes from the paper's model of real people (`paper-human`).
HUMANS: dict[str, str | None] = {
    "simulated": "sim-human",
    "paper-human": "paper-human",
    "playback": None,
}
# Family of simulated people (a HUMANS label) -> the metrics key of its runs' human-likeness.
LIKENESS_KEYS = {"simulated": "human_likeness", "paper-human": "human_likeness_paper_human"}
# The motion judge's reference group: the demonstrations of both test splits.
HUMAN_HUMAN = "human-human"


@dataclass(frozen=True)
class Settings:
    """Sizes of the experiment; ``quick`` shrinks everything for tests and smoke runs."""

    seed: int = 0
    quick: bool = False
    train: bool = False
    workers: int = 2
    episodes_per_cell: int = 10
    plan_samples: int = 16
    plan_start_every: int = 60
    # Table I for the co-policies (and their RRT): a closed loop samples one plan per sample
    # and policy step (30 per start), so fewer samples and starts keep it within minutes
    copolicy_plan_samples: int = 4
    copolicy_start_every: int = 300
    copolicy_episodes_per_cell: int = 5  # Table III: their episodes take 10 plans per second
    train_epochs: int | None = None  # --train: the fast preset's epochs (None: the preset's)
    finetune_epochs: int | None = None  # --train: both fine-tunings' epochs (None: their own)

    @classmethod
    def make(cls, quick: bool = False, **kw: Any) -> Settings:
        given = {k: v for k, v in kw.items() if v is not None}
        if quick:
            given = {
                "episodes_per_cell": 2,
                "plan_samples": 4,
                "plan_start_every": 150,
                "copolicy_plan_samples": 2,
                "copolicy_start_every": 600,
                "copolicy_episodes_per_cell": 2,
                "train_epochs": 2,
                "finetune_epochs": 1,
                **given,
            }
        return cls(quick=quick, **given)


class Timer:
    """Wall time of each named part, for the report."""

    def __init__(self) -> None:
        self.parts: dict[str, float] = {}

    @contextmanager
    def part(self, name: str) -> Iterator[None]:
        start = time.monotonic()
        try:
            yield
        finally:
            self.parts[name] = round(time.monotonic() - start, 2)


def _model_spec(model: str | None, planners: dict[str, str]) -> dict[str, str]:
    """Point the "VRNN" planner at a trained model instead of the shipped one (the paper-model
    planner keeps its own)."""
    if model is None:
        return dict(planners)
    return {
        k: (f"{v}{'&' if '?' in v else '?'}model={model}" if k in SHIPPED_VRNN else v)
        for k, v in planners.items()
    }


def _plan_tables(
    data: Path, model: MotionModel, paper: MotionModel, settings: Settings, timer: Timer
) -> tuple[dict[str, dict[str, Any]], list[FuturesPanel]]:
    from cocarry.eval.plans import CoPolicyPlans, RRTPlans, VRNNPlans, evaluate_plans
    from cocarry.models.copolicy import FRAME_STEP, load_policy

    tables: dict[str, dict[str, Any]] = {}
    panels: list[FuturesPanel] = []
    # Each VRNN beside a centralized RRT that starts at the same frames and is scored at the
    # same frame step (L2 sums over the plan's steps, so only equal steps compare); the
    # co-policies likewise beside one RRT at their policy step. name -> (source, samples, every)
    sources: dict[str, tuple[PlanSource, int, int]] = {}
    dense = (settings.plan_samples, settings.plan_start_every)
    for name, m in (("", model), ("-paper", paper)):
        rrt = "Centralized RRT" + (f" (step {m.frame_skip})" if name else "")
        history = m.history_steps * m.frame_skip
        sources[rrt] = (RRTPlans(history_frames=history, frame_step=m.frame_skip), *dense)
        sources["VRNN" + name] = (VRNNPlans(m, name="vrnn" + name), *dense)
    sparse = (settings.copolicy_plan_samples, settings.copolicy_start_every)
    history = model.history_steps * model.frame_skip  # the VRNN's: the same start frames
    sources[f"Centralized RRT (step {FRAME_STEP})"] = (
        RRTPlans(history_frames=history, frame_step=FRAME_STEP),
        *sparse,
    )
    for label, kind in COPOLICIES.items():
        policy = load_policy(kind)
        sources[label] = (CoPolicyPlans(policy, kind, history_frames=history), *sparse)
    for short, split in SPLITS.items():
        episodes = load_split(data, split)
        for name, (source, samples, every) in sources.items():
            with timer.part(f"table1/{short}/{name}"):
                result = evaluate_plans(
                    source,
                    episodes,
                    n_samples=samples,
                    horizon_frames=90,
                    start_every=every,
                    seed=settings.seed,
                    figure_maps=2,
                )
            tables[f"{short}/{name}"] = {
                k: v for k, v in result.summary.items() if k != "per_episode"
            }
            panels += result.panels
    return tables, panels


def _teams(
    data: Path, out: Path, planners: dict[str, str], settings: Settings, timer: Timer
) -> dict[str, Any]:
    """Every Table III cell as tasks (cached per episode under OUT/teams), in one timed sweep
    per group of planners: the paper's, the co-policies (on the first
    ``copolicy_episodes_per_cell`` of the same scenarios) and the human-like settings
    (:data:`HUMANLIKE`). Task indices (which seed each episode) number the paper's planners'
    cells first, split by split, then the co-policies', then the human-like settings', so
    adding a group leaves the others' episodes as they were."""
    cells: list[dict[str, Any]] = []
    by_split = {
        short: resolve_scenarios(f"data:{short}", settings.episodes_per_cell, settings.seed, data)
        # data:LABEL, not the bare label: a bare `unseen` is the built-in map set, without
        # ground truth
        for short in SPLITS
    }
    first = dict.fromkeys(GROUPS, 0)
    for short, split in SPLITS.items():
        scenarios, files = by_split[short]
        for planner, spec in planners.items():
            group = _group(planner)
            n = (
                min(settings.copolicy_episodes_per_cell, len(scenarios))
                if group == COPOLICY_GROUP
                else len(scenarios)
            )
            for human, partner in HUMANS.items():
                human_spec = partner or f"data:{data}/{split}"
                cell_tasks = tasks_for(
                    scenarios[:n],
                    spec,
                    human_spec,
                    settings.seed,
                    ground_truth=files[:n],
                    first_index=first[group],
                )
                cells.append(
                    {"maps": short, "planner": planner, "human": human, "tasks": cell_tasks}
                )
                first[group] += len(cell_tasks)
    # each group's indices come after those of the groups before it
    offsets, total = {}, 0
    for group in GROUPS:
        offsets[group], total = total, total + first[group]
    tasks: dict[str, list[Task]] = {g: [] for g in GROUPS}
    for cell in cells:
        group = _group(cell["planner"])
        cell["tasks"] = [replace(t, index=t.index + offsets[group]) for t in cell["tasks"]]
        tasks[group] += cell["tasks"]
    results = []
    for group, label in GROUPS.items():
        with timer.part(f"table2/episodes{label}"):
            results += run_sweep(tasks[group], out / "teams", workers=settings.workers)
    by_index = {r["task"]["index"]: r for r in results}
    for cell in cells:
        cell["results"] = [by_index[t.index] for t in cell.pop("tasks")]
    return {"cells": cells}


# Groups of planners, each swept on its own (its timer label) and numbered after the ones before.
COPOLICY_GROUP = "co-policies"
GROUPS = {"paper": "", COPOLICY_GROUP: " (co-policies)", "human-like": " (human-like)"}


def _group(planner: str) -> str:
    if planner in COPOLICIES:
        return COPOLICY_GROUP
    return "human-like" if planner in HUMANLIKE else "paper"


def reproduce(
    out_dir: str | Path,
    *,
    data: str | Path | None = None,
    model: str | None = None,
    settings: Settings = Settings(),
    progress: bool = True,
) -> dict[str, Any]:
    """Run everything (module docstring) and write ``report.md`` and ``metrics.json``."""
    from cocarry.eval.report import write_reproduce_report
    from cocarry.models.checkpoint import load_model

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    data_dir = Path(data) if data is not None else out / "dataset"
    timer = Timer()
    with timer.part("dataset"):
        manifest = build_dataset(
            data_dir,
            settings.seed,
            workers=settings.workers,
            progress=progress,
            quick=settings.quick,
        )
    if settings.train:
        from cocarry.eval.figures import training_futures_figure
        from cocarry.models.training import train
        from cocarry.models.training_config import load_config

        with timer.part("training"):
            stages = (  # run directory, preset, overrides
                ("train", "fast", {"epochs": settings.train_epochs}),
                (
                    "finetune",
                    "rollout",
                    {"epochs": settings.finetune_epochs, "init": str(out / "train")},
                ),
                (
                    "spread",
                    "energy",
                    {"epochs": settings.finetune_epochs, "init": str(out / "finetune")},
                ),
            )
            for run, preset, changes in stages:
                train(
                    data_dir,
                    out / run,
                    load_config(preset),
                    overrides={"seed": settings.seed, **changes},
                    resume=(out / run / "last.pt").exists(),
                    progress=progress,
                    figure=training_futures_figure,
                )
        model = str(out / "spread")
    motion = load_model(model)
    planners = _model_spec(model, PLANNERS)

    tables1, panels = _plan_tables(data_dir, motion, load_model("paper"), settings, timer)
    teams = _teams(data_dir, out, planners, settings, timer)

    with timer.part("tables2-3"):
        table3: dict[str, dict[str, Any]] = {}
        table2: dict[str, dict[str, Any]] = {}
        # human family -> planner -> its runs with that family's simulated people
        runs: dict[str, dict[str, list[Episode]]] = {family: {} for family in LIKENESS_KEYS}
        truths: dict[str, Episode] = {}
        for cell in teams["cells"]:
            key = f"{cell['maps']}/{cell['planner']}/{cell['human']}"
            table3[key] = aggregate(cell["results"])
            cell_runs = [load_episode(r["episode"]) for r in cell["results"]]
            gts = [
                truths.setdefault(
                    r["task"]["ground_truth"], load_episode(r["task"]["ground_truth"])
                )
                for r in cell["results"]
            ]
            table2[key] = trajectory_comparison(cell_runs, gts)
            if cell["human"] in runs:
                runs[cell["human"]].setdefault(cell["planner"], []).extend(cell_runs)
    with timer.part("human-likeness"):
        human_human = [e for s in JUDGE_SPLITS for e in load_split(data_dir, s)]
        likeness = {
            key: human_likeness(human_human, runs[family], seed=settings.seed)
            for family, key in LIKENESS_KEYS.items()
        }
    with timer.part("motion-judge"):
        motion_judge = _motion_judge(data_dir, runs["simulated"])

    metrics = {
        "seed": settings.seed,
        "settings": asdict(settings),
        "versions": _versions(),
        "machine": {
            "platform": platform.platform(),
            "processor": platform.processor() or platform.machine(),
            "cpus": _cpu_count(),
        },
        "dataset": {
            "dir": str(data_dir),
            "counts": manifest.get("counts"),
            "dyads": manifest.get("dyads", {}).get("overall"),
        },
        "model": motion.meta.get("checkpoint"),
        "planners": planners,
        "table1_plans": tables1,
        "table3_task": table3,
        "table2_trajectories": table2,
        # the judge against the same demonstrations, once per family of simulated people
        **likeness,
        "motion_judge": motion_judge,
    }
    metrics["timings_s"] = timer.parts  # the report's own time is added after it is written
    with timer.part("report"):
        write_reproduce_report(out, metrics, teams["cells"], panels, data_dir)
    atomic_write_text(out / "metrics.json", json.dumps(metrics, indent=2, default=_json_default))
    return metrics


def _motion_judge(data: Path, runs_by_planner: dict[str, list[Episode]]) -> dict[str, Any]:
    """The motion judge (:mod:`cocarry.eval.motion_judge`, under the paper's model whatever
    model the planner uses): the human-human demonstrations of each test split and of both
    together (the reference), and each planner's Table III runs with simulated people."""
    from cocarry.eval.motion_judge import judge_groups

    demos = {f"human-human/{short}": load_split(data, split) for short, split in SPLITS.items()}
    groups = {
        **demos,
        HUMAN_HUMAN: [e for eps in demos.values() for e in eps],
        **runs_by_planner,
    }
    return judge_groups(groups, reference=HUMAN_HUMAN)


def _cpu_count() -> int:
    import os

    return (
        len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    )


def _versions() -> dict[str, str]:
    import gymnasium
    import numpy
    import torch

    return {
        "cocarry": __version__,
        "python": platform.python_version(),
        "numpy": numpy.__version__,
        "torch": torch.__version__,
        "gymnasium": gymnasium.__version__,
    }


def _json_default(value: Any) -> Any:
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    raise TypeError(f"not JSON serialisable: {type(value)}")
