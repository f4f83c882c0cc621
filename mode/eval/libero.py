"""LIBERO evaluation: the episode factory and `evaluate_libero` (same eval_info.json as
Meta-World).

For evaluation seed s and episode k the task starts from LIBERO's official initial state k (of 50
per task) with the simulator seeded by layout_seed = s * 1000 + k (mode.envs.libero).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Callable

from ..envs.libero import LiberoTask, suite_tasks
from .harness import check_seeds, load_agent, rollout, run_evaluation


def make_libero_episode(policy: str, suite: str, compiled: bool = False, weights: str = "float32",
                        compute: str = "float32",
                        max_steps: int | None = None) -> Callable[[dict], dict]:
    """Episode factory for EpisodePool: job {"task_index", "layout_seed", ...} -> rollout."""
    agent = load_agent(policy, compiled, weights, compute)
    cfg = agent.config
    envs: dict[int, LiberoTask] = {}

    def episode(job: dict) -> dict:
        i = job["task_index"]
        if i not in envs:
            envs[i] = LiberoTask(suite, i, cfg.cameras, cfg.image_size, cfg.state_key, max_steps)
        return rollout(envs[i], agent, job["layout_seed"], job.get("video"), "agentview",
                       cfg.image_size)

    return episode


def evaluate_libero(policy: str, suite: str = "libero_spatial", episodes_per_task: int = 10,
                    seeds: list[int] | tuple[int, ...] = (0,), out: str | Path | None = None,
                    workers: int = 1, compiled: bool = False, weights: str = "float32",
                    compute: str = "float32",
                    task_indices: list[int] | None = None, max_steps: int | None = None,
                    timeout_s: float = 1800.0, progress: bool = True) -> dict[str, Any]:
    """Evaluate a saved policy on a LIBERO suite; the same eval_info.json as Meta-World."""
    names = suite_tasks(suite)
    seeds = check_seeds(seeds, episodes_per_task, policy)
    indices = list(range(len(names))) if task_indices is None else list(task_indices)
    tasks = [names[i] for i in indices]
    jobs = [{"task": names[i], "task_index": i, "seed": s, "episode": k,
             "layout_seed": s * 1000 + k}
            for s in seeds for i in indices for k in range(episodes_per_task)]
    return run_evaluation("mode.eval.libero:make_libero_episode",
                          {"policy": str(policy), "suite": suite, "compiled": compiled,
                           "weights": weights, "compute": compute, "max_steps": max_steps},
                          jobs, tasks, seeds, Path(out) if out else None, workers, timeout_s,
                          progress, {"benchmark": suite, "policy": str(policy),
                                     "agent": "policy", "compiled": compiled,
                                     "dtype": weights if compiled else "float32",
                                     "compute": compute if compiled else "float32",
                                     "episodes_per_task": episodes_per_task})
