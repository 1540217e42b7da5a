"""Sweeps of episodes: any robot partner with any human partner on many scenarios.

A sweep is a list of :class:`Task` values (plain data, so they travel to worker processes and
Ray tasks). Each task runs one episode, saves it (dataset format) and caches its summary as
JSON next to it, atomically: killing a sweep loses at most the episodes in flight, and running
it again skips every cached task. Every random choice of a task flows from
``SeedSequence(seed, spawn_key=(index,))``, so the local pool, Ray and a single process give the
same results for the same seed, whatever the order in which tasks finish.

Partner specs are those of :mod:`cocarry.partners.protocol` (built-in names or
``module:factory``), plus ``data:DIR/SPLIT`` for the human slot: the recorded human actions of
each ground-truth demonstration in that dataset split, replayed open loop on its scenario while
the robot acts (the paper's "human data playback"). ``playback`` in the robot slot replays the
demonstration's robot actions likewise.
"""

from __future__ import annotations

import json
import os
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Callable, Iterable, Sequence

import multiprocessing
import numpy as np

from cocarry.atomic import atomic_write_text
from cocarry.data.episode import load_episode, save_episode
from cocarry.data.rollout import run_episode
from cocarry.partners.basic import Playback
from cocarry.partners.protocol import make_partner
from cocarry.sim.table_carry import MAX_STEPS

from .episodes import episode_summary

PLAYBACK = "playback"
DATA_PREFIX = "data:"


@dataclass(frozen=True)
class Task:
    """One episode of a sweep. ``ground_truth`` is the demonstration file the scenario came
    from (or None); it also feeds ``playback`` / ``data:`` partners."""

    index: int
    scenario: dict
    robot: str
    human: str
    seed: int
    max_steps: int = MAX_STEPS
    ground_truth: str | None = None

    @property
    def key(self) -> str:
        return f"ep-{self.index:05d}"


def _partner(spec: str, role: str, task: Task, rng: np.random.Generator):
    if spec == PLAYBACK or spec.startswith(DATA_PREFIX):
        if task.ground_truth is None:
            raise ValueError(f"{role} partner {spec!r} replays a demonstration, but task {task.index} has none")
        actions = load_episode(task.ground_truth).actions
        return Playback(actions[:, :2] if role == "robot" else actions[:, 2:], name=f"{spec}")
    return make_partner(spec, role, rng)


def run_task(task: Task, out_dir: str | os.PathLike[str]) -> dict[str, Any]:
    """Run (or load from the cache) one task; returns its summary dict."""
    out = Path(out_dir)
    cached = out / f"{task.key}.json"
    if cached.exists():
        summary = json.loads(cached.read_text())
        _check_same_task(cached, summary.get("task"), task)
        return summary
    ss = np.random.SeedSequence(task.seed, spawn_key=(task.index,))
    robot_rng, human_rng = (np.random.default_rng(s) for s in ss.spawn(2))
    robot = _partner(task.robot, "robot", task, robot_rng)
    human = _partner(task.human, "human", task, human_rng)
    ep = run_episode(
        task.scenario, robot, human, max_steps=task.max_steps,
        meta={"source": "robot", "participants": (task.robot, task.human), "seed": task.seed,
              "extra": {"task": task.index, "ground_truth": task.ground_truth}},
    )
    episode_path = save_episode(ep, out / "episodes" / f"{task.key}.npz")
    summary = {**episode_summary(ep), "task": asdict(task), "episode": str(episode_path)}
    atomic_write_text(cached, json.dumps(summary))
    return summary


def _check_same_task(path: Path, stored: Any, task: Task) -> None:
    """A cached summary is only reused for the task that produced it: the same directory
    swept with another partner, seed or scenario list would otherwise hand back the old
    results under the new names."""
    wanted = json.loads(json.dumps(asdict(task)))
    if stored == wanted:
        return
    stored = stored if isinstance(stored, dict) else {}
    diff = ["a different scenario" if k == "scenario" else f"{k} {stored.get(k)!r} (asked {wanted[k]!r})"
            for k in wanted if stored.get(k) != wanted[k]]  # scenarios are long: named, not shown
    raise ValueError(f"{path}: this output directory holds another sweep's episode ({'; '.join(diff)}); "
                     f"use another --out, or delete it to rerun")


def _one_thread_per_worker() -> None:
    """Pool workers share the cores: one compute thread each (numba, torch) avoids
    oversubscription, where threads of different workers wait on each other."""
    import numba
    import torch

    numba.set_num_threads(1)
    torch.set_num_threads(1)


def _run_local(tasks: Sequence[Task], out_dir: Path, workers: int, on_done: Callable[[dict], None]) -> None:
    if workers <= 1:
        for task in tasks:
            on_done(run_task(task, out_dir))
        return
    # spawn, not fork: torch and numba threads do not survive a fork reliably
    ctx = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=_one_thread_per_worker) as pool:
        futures = [pool.submit(run_task, task, out_dir) for task in tasks]
        try:
            for fut in as_completed(futures):
                on_done(fut.result())
        except BaseException:
            for fut in futures:
                fut.cancel()
            raise


def _run_ray(tasks: Sequence[Task], out_dir: Path, address: str | None, on_done: Callable[[dict], None]) -> None:
    try:
        import ray
    except ImportError as exc:  # pragma: no cover - depends on the install
        raise ValueError("--backend ray needs Ray: pip install 'cocarry[ray]'") from exc
    started_here = not ray.is_initialized()
    if started_here:
        ray.init(address=address, num_cpus=None if address else os.cpu_count(),
                 include_dashboard=False, log_to_driver=False, ignore_reinit_error=True)
    try:
        remote = ray.remote(num_cpus=1, runtime_env={"env_vars": {"NUMBA_NUM_THREADS": "1", "OMP_NUM_THREADS": "1"}})(run_task)
        pending = [remote.remote(task, str(out_dir)) for task in tasks]
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            on_done(ray.get(done[0]))
    finally:
        if started_here:
            ray.shutdown()


def run_sweep(
    tasks: Sequence[Task],
    out_dir: str | os.PathLike[str],
    *,
    workers: int = 1,
    backend: str = "local",
    ray_address: str | None = None,
    progress: bool = True,
) -> list[dict[str, Any]]:
    """Run every task (cached ones are read back) and return summaries in task order."""
    out = Path(out_dir)
    (out / "episodes").mkdir(parents=True, exist_ok=True)
    cached = {t.index for t in tasks if (out / f"{t.key}.json").exists()}
    todo = [t for t in tasks if t.index not in cached]
    results: dict[int, dict] = {t.index: run_task(t, out) for t in tasks if t.index in cached}
    bar = None
    if progress and todo:
        from tqdm.auto import tqdm

        bar = tqdm(total=len(todo), desc=f"episodes ({len(results)} cached)", unit="ep")

    def on_done(summary: dict) -> None:
        results[summary["task"]["index"]] = summary
        if bar is not None:
            bar.update(1)

    try:
        if backend == "local":
            _run_local(todo, out, workers, on_done)
        elif backend == "ray":
            _run_ray(todo, out, ray_address, on_done)
        else:
            raise ValueError(f"backend must be 'local' or 'ray', got {backend!r}")
    finally:
        if bar is not None:
            bar.close()
    return [results[t.index] for t in tasks]


def tasks_for(
    scenarios: Iterable[dict],
    robot: str,
    human: str,
    seed: int,
    *,
    ground_truth: Sequence[str | None] | None = None,
    max_steps: int = MAX_STEPS,
    first_index: int = 0,
) -> list[Task]:
    """One task per scenario, indexed from ``first_index`` (several cells can share a sweep)."""
    scenarios = list(scenarios)
    gt = list(ground_truth) if ground_truth is not None else [None] * len(scenarios)
    return [Task(first_index + i, sc, robot, human, seed, max_steps, g) for i, (sc, g) in enumerate(zip(scenarios, gt))]
