"""LIBERO evaluation: the episode factory and `evaluate_libero` (same eval_info.json as
Meta-World).

For evaluation seed s and episode k the task starts from LIBERO's official initial state k (of 50
per task) with the simulator seeded by layout_seed = s * 1000 + k (mode.envs.libero).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Callable

import numpy as np

from ..envs.libero import LiberoTask, suite_tasks
from ..envs.libero_expert import REVISION, PickPlaceExpert, goal_of
from .harness import (check_seeds, check_settings, load_agent, precision_of, rollout,
                      run_evaluation)


class ExpertAgent:
    """The scripted pick-and-place expert (mode.envs.libero_expert) behind the agent interface:
    it reads the simulator's raw observation, which its task exposes to it."""

    def __init__(self, env: LiberoTask):
        self.env, self.goal = env, goal_of(env.parsed_problem)
        env.expose_raw = True
        self.expert: PickPlaceExpert | None = None

    def reset(self) -> None:
        self.expert = None

    def select_action(self, obs: dict[str, Any]) -> np.ndarray:
        if self.expert is None:
            self.expert = PickPlaceExpert(self.goal, np.random.default_rng(self.env.layout_seed))
        return self.expert.act(obs["libero.raw"])


def make_libero_episode(policy: str | None, suite: str, compiled: bool = False,
                        weights: str = "float32", compute: str = "float32",
                        max_steps: int | None = None,
                        asynchronous: dict[str, Any] | None = None,
                        settings: dict[str, Any] | None = None) -> Callable[[dict], dict]:
    """Episode factory for EpisodePool: job {"task_index", "layout_seed", ...} -> rollout.
    policy=None drives the scripted expert (state only, no renderer); `asynchronous`: the
    AsyncPolicy settings the policy runs through (as for Meta-World); `settings`: other values
    of the policy's inference settings (load_agent)."""
    agent = None if policy is None else load_agent(policy, compiled, weights, compute,
                                                   asynchronous, settings)
    envs: dict[int, tuple[LiberoTask, Any]] = {}

    def episode(job: dict) -> dict:
        i = job["task_index"]
        if i not in envs:
            if agent is None:
                env = LiberoTask(suite, i, (), 128, None, max_steps)
                envs[i] = (env, ExpertAgent(env))
            else:
                cfg = agent.config
                envs[i] = (LiberoTask(suite, i, cfg.cameras, cfg.image_size, cfg.state_key,
                                      max_steps), agent)
        env, actor = envs[i]
        size = 128 if agent is None else agent.config.image_size
        out = rollout(env, actor, job["layout_seed"], job.get("video"), "agentview", size)
        return {**out, "precision": precision_of(agent)}

    return episode


def evaluate_libero(policy: str | None, suite: str = "libero_spatial", episodes_per_task: int = 10,
                    seeds: list[int] | tuple[int, ...] = (0,), out: str | Path | None = None,
                    workers: int = 1, compiled: bool = False, weights: str = "float32",
                    compute: str = "float32",
                    task_indices: list[int] | None = None, max_steps: int | None = None,
                    timeout_s: float = 1800.0, progress: bool = True,
                    asynchronous: dict[str, Any] | None = None,
                    settings: dict[str, Any] | None = None) -> dict[str, Any]:
    """Evaluate a saved policy (None: the scripted expert) on a LIBERO suite; the same
    eval_info.json as Meta-World. `asynchronous`: AsyncPolicy settings (lead, join,
    n_action_steps, ...), `settings`: other values of the policy's inference settings, as
    mode.eval.evaluate takes them."""
    if asynchronous is not None and policy is None:
        raise ValueError("asynchronous: the scripted expert has no chunks to compute ahead")
    check_settings(policy, asynchronous, settings)
    names = suite_tasks(suite)
    seeds = check_seeds(seeds, episodes_per_task, policy)
    indices = list(range(len(names))) if task_indices is None else list(task_indices)
    tasks = [names[i] for i in indices]
    jobs = [{"task": names[i], "task_index": i, "seed": s, "episode": k,
             "layout_seed": s * 1000 + k}
            for s in seeds for i in indices for k in range(episodes_per_task)]
    return run_evaluation("mode.eval.libero:make_libero_episode",
                          {"policy": None if policy is None else str(policy), "suite": suite,
                           "compiled": compiled,
                           "weights": weights, "compute": compute, "max_steps": max_steps,
                           "asynchronous": asynchronous, "settings": settings},
                          jobs, tasks, seeds, Path(out) if out else None, workers, timeout_s,
                          progress, {"benchmark": suite,
                                     "policy": None if policy is None else str(policy),
                                     "agent": "scripted-expert" if policy is None else "policy",
                                     **({"expert_revision": REVISION} if policy is None else {}),
                                     "compiled": compiled,
                                     "dtype": weights if compiled else "float32",
                                     "compute": compute if compiled else "float32",
                                     "async": asynchronous, "settings": settings or None,
                                     "episodes_per_task": episodes_per_task})
