"""The rollout harness every benchmark driver shares: episodes in an EpisodePool, failures
recorded with their errors, per-task / per-seed summaries, eval_info.json.

An episode whose simulator raises, crashes or hangs past `timeout_s` is recorded as a failure with
its error, and the evaluation goes on. Success is averaged per task and over tasks for each seed;
the spread is the standard deviation over seeds.

eval_info.json (format "mode-eval/1"):
  {"format", "benchmark", "policy", "agent", "compiled", "dtype" (the weight format), "compute",
   "async" (the AsyncPolicy settings, or null), "control_hz", "tasks",
   "seeds", "episodes_per_task",
   "episodes": [{"task", "seed", "episode", "layout_seed", "success", "length", "wall_s",
                 "step_ms_mean", "replans", "replan_ms_median", "sum_reward", "max_reward",
                 "precision" (the compute a compiled agent ran at: with weights = compute =
                 "auto", compile_cached's choice in that worker),
                 "seam_jump", "inner_jump" (mean |a_t - a_{t-1}| over action dimensions where a
                 new chunk takes over, agent.seam, and between actions of one chunk),
                 "error", "video"}],
   "per_task": {task: {"success_mean", "success_std", "per_seed", "mean_length", "episodes"}},
   "per_seed": {seed: success over tasks},
   "aggregate": {"success_mean", "success_std", "episodes", "failed_with_error",
                 "wall_s" (this run's), "resumed_episodes" (read back from the journal of a run
                 cut short, mode.eval.journal),
                 "step_ms_mean", "replan_ms_median", "replan_ms_p95",
                 "step_ms_p50", "step_ms_p99" (over every control step of every episode),
                 "seam_jump", "inner_jump" (means over the episodes that have them),
                 "step_ms_p99_steady", "step_ms_max_steady" (without each episode's first
                 step, which waits for the first chunk)},
   "overall", "per_group": lerobot-eval's fields (mode.eval.lerobot_info), "machine": {...}}
Beside it, lerobot_eval_info.json holds lerobot-eval's eval_info exactly (its "per_task" list
would collide with mode's "per_task" dict here). Both are strict JSON: no value is a bare NaN.
"""

from __future__ import annotations

import contextlib
import os
import platform
import time
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np

from ..envs.runner import EpisodePool
from ..inference import AsyncPolicy, compile_cached
from ..policy import MoDEPolicy
from .journal import JOB_KEYS, EpisodeJournal, fingerprint, job_key
from .lerobot_info import lerobot_eval_info, strict_json
from .plots import plot_success

FORMAT = "mode-eval/1"


def rollout(env: Any, agent: Any, layout_seed: int, video: str | None = None,
            video_camera: str = "corner", video_size: int = 224,
            control_hz: float | None = None) -> dict[str, Any]:
    """One episode of `agent` (reset / select_action) from the layout of `layout_seed`.

    `env`: reset(seed) -> obs, step(action) -> (obs, success, done), policy_obs(obs), render(camera,
    size), t (steps taken): MetaWorldTask or envs.libero.LiberoTask. `control_hz` paces the loop
    as a robot's controller would (each step starts 1 / control_hz after the previous one, when
    the step finished in time), so a background chunk computation has that time to run."""
    import torch
    torch.manual_seed(layout_seed)                    # the sampler's noise: reproducible
    obs = env.reset(layout_seed)
    agent.reset()
    frames = [env.render(video_camera, video_size)] if video else []
    step_s: list[float] = []
    replan_s: list[float] = []
    rewards: list[float] = []
    seam_jumps: list[float] = []        # mean |a_t - a_{t-1}| where a new chunk takes over
    inner_jumps: list[float] = []       # ... and between actions of one chunk
    previous = None
    success = done = False
    t0 = time.perf_counter()
    tick = t0
    while not done:
        queue = getattr(agent, "_queue", None)
        replans = queue is not None and len(queue) == 0
        t = time.perf_counter()
        action = agent.select_action(env.policy_obs(obs))
        dt = time.perf_counter() - t
        step_s.append(dt)
        if replans:
            replan_s.append(dt)
        current = np.asarray(action, dtype=np.float64).reshape(-1)
        if previous is not None:
            jump = float(np.abs(current - previous).mean())
            (seam_jumps if getattr(agent, "seam", False) else inner_jumps).append(jump)
        previous = current
        obs, success, done = env.step(current)
        if getattr(env, "reward", None) is not None:
            rewards.append(env.reward)
        if video:
            frames.append(env.render(video_camera, video_size))
        if control_hz:
            tick = max(tick + 1.0 / control_hz, time.perf_counter())
            time.sleep(max(0.0, tick - time.perf_counter()))
    out = {"success": success, "length": env.t, "wall_s": time.perf_counter() - t0,
           "step_ms_mean": 1e3 * float(np.mean(step_s)), "replans": len(replan_s),
           "step_ms": [1e3 * s for s in step_s],
           "replan_ms": [1e3 * s for s in replan_s],
           "replan_ms_median": 1e3 * float(np.median(replan_s)) if replan_s else None,
           "sum_reward": float(np.sum(rewards)) if rewards else None,
           "max_reward": float(np.max(rewards)) if rewards else None,
           "seam_jump": float(np.mean(seam_jumps)) if seam_jumps else None,
           "inner_jump": float(np.mean(inner_jumps)) if inner_jumps else None,
           # What the episode did, where the task can tell (LIBERO pick-and-place: the objects
           # lifted and the failure's class, mode.envs.libero_outcome).
           "outcome": env.episode_outcome() if hasattr(env, "episode_outcome") else None,
           "video": None}
    if video:
        out["video"] = write_video(video, frames)
    return out


def write_video(path: str, frames: list[np.ndarray], fps: int = 30) -> str | None:
    try:
        import imageio.v2 as imageio
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        imageio.mimwrite(path, frames, fps=fps, macro_block_size=1)
        return path
    except Exception as err:                    # no ffmpeg: the rollout still counts
        return f"not written: {type(err).__name__}: {err}"


def load_agent(policy: str, compiled: bool, weights: str, compute: str = "float32",
               asynchronous: dict[str, Any] | None = None,
               settings: dict[str, Any] | None = None) -> Any:
    """A saved instruction-conditioned policy, with other inference `settings` of its config
    when given (MoDEPolicy.from_pretrained), optionally through compile_cached in the weight
    format `weights` at compute precision `compute` (both "auto": compile_cached's
    precision="auto"), and through an AsyncPolicy with the settings `asynchronous` (lead, join,
    ...) when given."""
    agent = MoDEPolicy.from_pretrained(policy, **(settings or {}))
    if agent.config.goal != "task":
        raise ValueError(f"{policy}: a goal-state policy needs goal states; simulation "
                         "evaluation runs instruction-conditioned policies (goal='task')")
    if compiled and "auto" in (weights, compute):
        if (weights, compute) != ("auto", "auto"):
            raise ValueError(f"weights={weights!r}, compute={compute!r}: 'auto' (compile_cached's "
                             "precision='auto') sets both; give both as 'auto'")
        agent = compile_cached(agent, precision="auto")
    elif compiled:
        agent = compile_cached(agent, weights=weights, compute=compute)
    return agent if asynchronous is None else AsyncPolicy(agent, **asynchronous)


def check_settings(policy: str | None, asynchronous: dict[str, Any] | None,
                   settings: dict[str, Any] | None) -> None:
    """Refuse other inference settings that the policy cannot take (an unknown key, a bad
    value, one AsyncPolicy refuses) here, before any simulator worker loads it with them."""
    if not settings:
        return
    if policy is None:
        raise ValueError("settings: the scripted expert has no policy settings")
    agent = load_agent(policy, False, "float32", asynchronous=asynchronous, settings=settings)
    if isinstance(agent, AsyncPolicy):
        agent.close()


def precision_of(agent: Any) -> str | None:
    """The compute a compiled agent runs at (its precision='auto' choice included); None for
    an uncompiled one."""
    if isinstance(agent, AsyncPolicy):
        agent = agent.policy
    fast = getattr(agent, "fast", None)                 # a CachedPolicy's CachedMoDE
    return None if fast is None else fast.compute


def memory_mb() -> tuple[float, float] | tuple[None, None]:
    """(current, peak) resident set of this process in MiB from /proc (VmHWM is reset by exec,
    unlike ru_maxrss, which a child inherits from the parent that forked it); (None, None)
    where there is no /proc."""
    fields = {}
    try:
        with open("/proc/self/status") as f:
            for line in f:
                key, _, value = line.partition(":")
                fields[key] = value.split()
    except OSError:
        return None, None
    return float(fields["VmRSS"][0]) / 1024, float(fields["VmHWM"][0]) / 1024


def machine_info() -> dict[str, Any]:
    """The CPU model and its kernel-relevant flags, the active kernel level, torch, Python and
    the commit the installed mode was built from."""
    from ..inference.native import build_info, cpu_info
    cpu = cpu_info()
    return {"cpu": cpu["model"], "cores": cpu["cores"], "cpu_flags": cpu["flags"],
            "kernel_isa": cpu["kernel_isa"], "torch": cpu["torch"],
            "python": platform.python_version(), "mode_commit": build_info().get("commit")}


def mean_of(episodes: list[dict], key: str) -> float | None:
    """The mean over episodes of a per-episode figure, leaving out those without it."""
    values = [e[key] for e in episodes if e.get(key) is not None]
    return float(np.mean(values)) if values else None


def outcome_counts(episodes: list[dict]) -> dict[str, int] | None:
    """Episodes per outcome class (rollout's "outcome"), None when no episode has one."""
    classes = [e["outcome"]["class"] for e in episodes if e.get("outcome")]
    return dict(sorted(Counter(classes).items())) if classes else None


def never_closed(episodes: list[dict]) -> int | None:
    """Failed episodes whose gripper was never commanded closed (mode.envs.libero_outcome's
    "closes"), None when no episode counted its closes."""
    counted = [e for e in episodes if (e.get("outcome") or {}).get("closes") is not None]
    return sum(not e["success"] and e["outcome"]["closes"] == 0 for e in counted) \
        if counted else None


def summarize(episodes: list[dict], tasks: list[str], seeds: list[int]) -> dict[str, Any]:
    per_task: dict[str, Any] = {}
    by_seed = {s: [] for s in seeds}
    for task in tasks:
        mine = [e for e in episodes if e["task"] == task]
        rates = {s: float(np.mean([e["success"] for e in mine if e["seed"] == s])) for s in seeds}
        for s, r in rates.items():
            by_seed[s].append(r)
        per_task[task] = {"success_mean": float(np.mean(list(rates.values()))),
                          "success_std": float(np.std(list(rates.values()))),
                          "per_seed": {str(s): r for s, r in rates.items()},
                          "mean_length": float(np.mean([e["length"] for e in mine])),
                          "episodes": len(mine), "outcomes": outcome_counts(mine),
                          "never_closed": never_closed(mine)}
    per_seed = {str(s): float(np.mean(r)) for s, r in by_seed.items()}
    replans = [ms for e in episodes for ms in e.get("replan_ms", [])]
    every_step = [ms for e in episodes for ms in e.get("step_ms", [])]
    # Without each episode's first step, which always waits for its first chunk.
    steady = [ms for e in episodes for ms in e.get("step_ms", [])[1:]]
    steps = [e["step_ms_mean"] for e in episodes if e.get("step_ms_mean") is not None]
    aggregate = {
        "success_mean": float(np.mean(list(per_seed.values()))),
        "success_std": float(np.std(list(per_seed.values()))),
        "episodes": len(episodes),
        "failed_with_error": sum(e["error"] is not None for e in episodes),
        "step_ms_mean": float(np.mean(steps)) if steps else None,
        "replan_ms_median": float(np.median(replans)) if replans else None,
        "replan_ms_p95": float(np.percentile(replans, 95)) if replans else None,
        "step_ms_p50": float(np.percentile(every_step, 50)) if every_step else None,
        "step_ms_p99": float(np.percentile(every_step, 99)) if every_step else None,
        "step_ms_p99_steady": float(np.percentile(steady, 99)) if steady else None,
        "step_ms_max_steady": float(np.max(steady)) if steady else None,
        "seam_jump": mean_of(episodes, "seam_jump"),
        "inner_jump": mean_of(episodes, "inner_jump"),
        "outcomes": outcome_counts(episodes),
        "never_closed": never_closed(episodes),
    }
    return {"per_task": per_task, "per_seed": per_seed, "aggregate": aggregate}


def check_seeds(seeds: Any, episodes_per_task: int, policy: str | None) -> list[int]:
    seeds = [int(s) for s in seeds]
    if not seeds or len(set(seeds)) != len(seeds):
        raise ValueError(f"seeds {seeds}: give one or more distinct evaluation seeds")
    if episodes_per_task < 1:
        raise ValueError(f"episodes_per_task={episodes_per_task}: must be >= 1")
    if policy is not None and not Path(policy).is_dir():
        raise ValueError(f"--policy {policy}: no such directory (a save_pretrained folder)")
    return seeds


def run_evaluation(factory: str, factory_args: dict[str, Any], jobs: list[dict],
                   tasks: list[str], seeds: list[int], out: Path | None, workers: int,
                   timeout_s: float, progress: bool, meta: dict[str, Any]) -> dict[str, Any]:
    """Run episode jobs ({"task", "seed", "episode", "layout_seed"[, "video"]}) in an
    EpisodePool, record failures with their errors, summarise, and write eval_info.json.
    With `out`, finished episodes are journaled as they land (mode.eval.journal) and a rerun
    of the same evaluation after an interruption runs only the episodes still missing."""
    journal = None
    episodes = []
    if out is not None:
        from ..inference.native import build_info
        journal = EpisodeJournal(out, fingerprint(factory, factory_args, jobs, meta,
                                                  build_info().get("commit")))
        done = journal.done()
        episodes = [done[job_key(j)] for j in jobs if job_key(j) in done]
        jobs = [j for j in jobs if job_key(j) not in done]
    resumed = len(episodes)
    bar = None
    if progress:
        from ..utils.progress import progress_bar
        bar = progress_bar(len(jobs), "eval")
    t0 = time.perf_counter()
    if jobs:
        cores = os.cpu_count() or 1
        pool = EpisodePool(factory, factory_args, workers=workers, timeout_s=timeout_s,
                           threads_per_worker=max(1, cores // max(workers, 1)))
        for job in jobs:
            pool.submit(job)
        with pool, journal or contextlib.nullcontext():
            for _, job, result, error in pool.results():
                record = {k: job[k] for k in JOB_KEYS}
                if result is None:
                    record.update(success=False, length=0, wall_s=None, step_ms_mean=None,
                                  replans=0, replan_ms=[], step_ms=[], replan_ms_median=None,
                                  sum_reward=None, max_reward=None, seam_jump=None,
                                  inner_jump=None, outcome=None, video=None)
                else:
                    record.update(result)
                record["error"] = error
                episodes.append(record)
                if journal is not None and error is None:
                    journal.append(record)
                if bar is not None:
                    bar.update(1)
                    rate = np.mean([e["success"] for e in episodes])
                    bar.set_postfix(success=f"{rate:.2f}", refresh=False)
    if bar is not None:
        bar.close()
    episodes.sort(key=lambda e: (e["seed"], tasks.index(e["task"]), e["episode"]))
    info = {"format": FORMAT, **meta, "tasks": tasks, "seeds": seeds,
            **summarize(episodes, tasks, seeds), "machine": machine_info()}
    # wall_s is this run's: the resumed episodes' time was spent by the run that journaled them.
    info["aggregate"]["wall_s"] = time.perf_counter() - t0
    info["aggregate"]["resumed_episodes"] = resumed
    for e in episodes:
        e.pop("replan_ms", None)
        e.pop("step_ms", None)
    info["episodes"] = episodes
    lerobot = lerobot_eval_info(episodes, tasks, str(meta.get("benchmark", "mode")),
                                info["aggregate"]["wall_s"])
    info["overall"], info["per_group"] = lerobot["overall"], lerobot["per_group"]
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        (out / "eval_info.json").write_text(strict_json(info) + "\n")
        (out / "lerobot_eval_info.json").write_text(strict_json(lerobot) + "\n")
        info["plot"] = plot_success(info, out / "success.png")
        journal.close(remove=True)
    return info


