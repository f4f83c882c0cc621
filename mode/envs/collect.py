"""Demonstrations from Meta-World's scripted experts, written in the robomimic/LIBERO layout.

Each attempt runs the expert on a fresh layout drawn from its seed and stops at success (or after
MAX_STEPS steps). Only successful episodes are kept; a task whose expert fails gets further
attempts on new seeds (up to `max_attempts` per demonstration asked for), and the expert's success
rate is reported. Episodes are streamed into the file as they finish, so image datasets never
sit in memory whole. Layout seeds: task index (in MT50 order) * 1,000,000 + attempt number, far
from the evaluation seeds (see mode.eval.metaworld).
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any, Callable, Iterator

import numpy as np

from ..data.hdf5 import write_demos
from .metaworld import (INSTRUCTIONS, MT50, MetaWorldTask, ScriptedExpert, policy_obs,
                        resolve_tasks)
from .runner import EpisodePool

SEEDS_PER_TASK = 1_000_000


def collect_seed(task: str, attempt: int) -> int:
    return MT50.index(task) * SEEDS_PER_TASK + attempt


def make_expert_episode(cameras: list[str], size: int) -> Callable[[dict], dict]:
    """Episode factory for EpisodePool: job {"task", "seed"} -> a recorded expert episode."""
    envs: dict[str, MetaWorldTask] = {}

    def episode(job: dict) -> dict:
        task = job["task"]
        if task not in envs:
            envs[task] = MetaWorldTask(task, cameras, size)
        env, expert = envs[task], ScriptedExpert(task)
        obs = env.reset(job["seed"])
        steps: list[dict[str, np.ndarray]] = []
        actions = []
        success = done = False
        while not done:
            action = expert.select_action(policy_obs(obs, env.instruction))[0]
            steps.append(obs)
            actions.append(action)
            obs, success, done = env.step(action)
        return {"task": task, "seed": job["seed"], "success": success,
                "instruction": env.instruction, "actions": np.stack(actions),
                "obs": {k: np.stack([s[k] for s in steps]) for k in steps[0]}}

    return episode


def collect_metaworld(tasks: str | list[str], episodes: int, out: str | Path,
                      cameras: list[str] | None = None, size: int = 128, workers: int = 2,
                      max_attempts: int = 3, timeout_s: float = 300.0,
                      progress: bool = True) -> dict[str, Any]:
    """Collect `episodes` successful expert demonstrations per task into `out` (HDF5).

    Returns the report: per task, demonstrations kept, attempts and the expert's success rate."""
    names = resolve_tasks(tasks)
    if episodes < 1:
        raise ValueError(f"episodes={episodes}: must be >= 1")
    cameras = list(cameras or [])
    report: dict[str, dict[str, Any]] = {t: {"kept": 0, "attempts": 0, "errors": 0}
                                         for t in names}
    t0 = time.perf_counter()
    pool = EpisodePool("mode.envs.collect:make_expert_episode",
                       {"cameras": cameras, "size": size}, workers=workers, timeout_s=timeout_s)
    for task in names:
        for k in range(episodes):
            pool.submit({"task": task, "seed": collect_seed(task, k)})
        report[task]["attempts"] = episodes
    bar = None
    if progress:
        from ..utils.progress import progress_bar
        bar = progress_bar(episodes * len(names), "collect")

    def stream() -> Iterator[dict[str, Any]]:
        for _, job, result, error in pool.results():
            r = report[job["task"]]
            if result is not None and result["success"]:
                r["kept"] += 1
                if bar is not None:
                    bar.update(1)
                yield {k: v for k, v in result.items() if k != "success"}
                continue
            r["errors"] += error is not None
            if r["attempts"] < max_attempts * episodes:     # replace the failed attempt
                pool.submit({"task": job["task"], "seed": collect_seed(job["task"],
                                                                       r["attempts"])})
                r["attempts"] += 1

    with pool:
        count = write_demos(out, stream(), attrs={
            "env_args": {"benchmark": "metaworld", "version": "3.1.1", "tasks": names,
                         "cameras": cameras, "image_size": size},
            "instructions": {t: INSTRUCTIONS[t] for t in names}})
    if bar is not None:
        bar.close()
    for task, r in report.items():
        r["expert_success_rate"] = r["kept"] / max(r["attempts"], 1)
    summary = {"file": str(out), "episodes": count, "tasks": report,
               "expert_success_rate": sum(r["kept"] for r in report.values()) /
               max(sum(r["attempts"] for r in report.values()), 1),
               "wall_s": time.perf_counter() - t0}
    Path(str(out) + ".json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary
