"""Demonstrations from Meta-World's scripted experts, written in the robomimic/LIBERO layout.

Each attempt runs the expert on a fresh layout drawn from its seed and stops at success (or after
MAX_STEPS steps). Only successful episodes are kept; a task whose expert fails gets further
attempts on new seeds (up to `max_attempts` per demonstration asked for), and the expert's success
rate is reported. Episodes are streamed into the file as they finish, so image datasets never
sit in memory whole. Layout seeds: task index (in MT50 order) * 1,000,000 + attempt number, far
from the evaluation seeds (see mode.eval.metaworld).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Callable

import numpy as np

from .collection import check_first_attempt, collect_episodes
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
                      progress: bool = True, first_attempt: int = 0) -> dict[str, Any]:
    """Collect `episodes` successful expert demonstrations per task into `out` (HDF5). Layout
    seeds are those of attempts first_attempt, first_attempt + 1, ... of each task: a held-out set
    starts above the attempts of the set it is held out from (at most max_attempts * episodes).

    Returns the report: per task, demonstrations kept, attempts and the expert's success rate."""
    names = resolve_tasks(tasks)
    if episodes < 1:
        raise ValueError(f"episodes={episodes}: must be >= 1")
    check_first_attempt(first_attempt, episodes, max_attempts, SEEDS_PER_TASK)
    cameras = list(cameras or [])
    pool = EpisodePool("mode.envs.collect:make_expert_episode",
                       {"cameras": cameras, "size": size}, workers=workers, timeout_s=timeout_s)
    jobs = [{"task": task, "seed": collect_seed(task, first_attempt + k)} for task in names
            for k in range(episodes)]
    return collect_episodes(
        pool, jobs,
        lambda job, attempt: {**job, "seed": collect_seed(job["task"], first_attempt + attempt)},
        episodes, out, max_attempts=max_attempts, progress=progress, attrs={
            "env_args": {"benchmark": "metaworld", "version": "3.1.1", "tasks": names,
                         "cameras": cameras, "image_size": size},
            "instructions": {t: INSTRUCTIONS[t] for t in names}})
