"""Meta-World evaluation: held-out layouts, the episode factory and `evaluate`.

For each evaluation seed s, task and episode k the layout is drawn from
eval_seed(s, task, k) = 10^9 + s * 10^6 + task index * 10^3 + k, disjoint from every collection
seed (< 5 * 10^7, mode.envs.collect). The sampler's noise is seeded from the same number, so a
rollout is reproducible.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Callable

from ..envs.metaworld import MT50, MetaWorldTask, ScriptedExpert, resolve_tasks
from .harness import (check_seeds, check_settings, load_agent, memory_mb, precision_of, rollout,
                      run_evaluation)

EVAL_SEED_BASE = 1_000_000_000
MAX_EPISODES_PER_TASK = 1000


def eval_seed(seed: int, task: str, episode: int) -> int:
    if not 0 <= episode < MAX_EPISODES_PER_TASK:
        raise ValueError(f"episode {episode}: at most {MAX_EPISODES_PER_TASK} per task and seed")
    if not 0 <= seed < 1000:
        raise ValueError(f"evaluation seed {seed}: must be in [0, 1000)")
    return EVAL_SEED_BASE + seed * 1_000_000 + MT50.index(task) * 1000 + episode


def make_agent_episode(policy: str | None, compiled: bool = False, weights: str = "float32",
                       compute: str = "float32", asynchronous: dict[str, Any] | None = None,
                       control_hz: float | None = None,
                       video_camera: str = "corner", video_size: int = 224,
                       settings: dict[str, Any] | None = None) -> Callable[[dict], dict]:
    """Episode factory for EpisodePool. policy=None drives Meta-World's scripted expert;
    `settings`: other values of the policy's inference settings (load_agent)."""
    agent = None
    cameras: tuple[str, ...] = ()
    size, state = 128, True
    if policy is not None:
        agent = load_agent(policy, compiled, weights, compute, asynchronous, settings)
        cfg = agent.config                 # MoDEPolicy, compiled policy or AsyncPolicy
        if cfg.state_key is not None and cfg.state_dim != 39:
            raise ValueError(f"{policy}: state_dim {cfg.state_dim}, Meta-World states are 39-d")
        cameras, size, state = tuple(cfg.cameras), cfg.image_size, cfg.state_key is not None
    envs: dict[str, MetaWorldTask] = {}

    def episode(job: dict) -> dict:
        task = job["task"]
        if task not in envs:
            envs[task] = MetaWorldTask(task, cameras, size, state)
        out = rollout(envs[task], agent if agent is not None else ScriptedExpert(task),
                      job["layout_seed"], job.get("video"), video_camera, video_size,
                      control_hz)
        return {**out, "worker_pid": os.getpid(), "worker_rss_mb": memory_mb()[0],
                "precision": precision_of(agent)}

    return episode


def evaluate(policy: str | None, tasks: str | list[str] = "mt10", episodes_per_task: int = 10,
             seeds: list[int] | tuple[int, ...] = (0,), out: str | Path | None = None,
             workers: int = 2, compiled: bool = False, weights: str = "float32", videos: int = 0,
             compute: str = "float32", asynchronous: dict[str, Any] | None = None,
             control_hz: float | None = None,
             timeout_s: float = 600.0, progress: bool = True,
             settings: dict[str, Any] | None = None) -> dict[str, Any]:
    """Roll out `policy` (a saved policy directory; None = the scripted expert) on Meta-World and
    return the eval_info dict (mode.eval.harness) (also written to out/eval_info.json with
    out/success.png when `out` is set). `asynchronous`: AsyncPolicy settings (lead, join,
    n_action_steps, overlap, ensemble_decay, on_late) to run the policy through one;
    `control_hz`: pace the control loop (see harness.rollout); `settings`: other values of the
    policy config's inference settings (mode.policy.config.INFERENCE_SETTINGS, e.g.
    {"replan_on_switch": [6]}), the weights untouched."""
    if asynchronous is not None and policy is None:
        raise ValueError("asynchronous: the scripted expert has no chunks to compute ahead")
    check_settings(policy, asynchronous, settings)
    names = resolve_tasks(tasks)
    seeds = check_seeds(seeds, episodes_per_task, policy)
    out = Path(out) if out is not None else None
    jobs = []
    for s in seeds:
        for task in names:
            for k in range(episodes_per_task):
                job = {"task": task, "seed": s, "episode": k,
                       "layout_seed": eval_seed(s, task, k)}
                if out is not None and s == seeds[0] and k < videos:
                    job["video"] = str(out / "videos" / f"{task}_seed{s}_ep{k}.mp4")
                jobs.append(job)
    return run_evaluation("mode.eval.metaworld:make_agent_episode",
                          {"policy": None if policy is None else str(policy),
                           "compiled": compiled, "weights": weights, "compute": compute,
                           "asynchronous": asynchronous, "control_hz": control_hz,
                           "settings": settings},
                          jobs, names, seeds, out, workers, timeout_s, progress,
                          {"benchmark": "metaworld", "policy": None if policy is None else
                           str(policy), "agent": "scripted-expert" if policy is None else
                           "policy", "compiled": compiled,
                           "dtype": weights if compiled else "float32",
                           "compute": compute if compiled else "float32",
                           "async": asynchronous, "control_hz": control_hz,
                           "settings": settings or None,
                           "episodes_per_task": episodes_per_task})
