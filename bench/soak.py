"""Soak: many compiled inferences and many evaluation episodes, with memory measured along the way.

  python bench/soak.py --policy DIR [--episodes 1000] [--inferences 10000]
(DIR: a saved Meta-World policy, e.g. mode-demo/run/policy from `mode demo`.)
Part 1 calls compile_cached(policy).predict_action_chunk `--inferences` times at batch 1 and
records this process's resident set (VmRSS) and peak (VmHWM) after warm-up, at each tenth and at
the end. Part 2 runs `--episodes` Meta-World episodes through the evaluation harness
(compile_cached, worker processes) and compares each worker's resident set over its first and
last ten episodes. Writes bench/results/soak.json.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import torch

import mode
from mode.envs.metaworld import MT10, MetaWorldTask
from mode.eval import evaluate, memory_mb


def inferences(policy_dir: str, n: int) -> dict:
    fast = mode.compile_cached(mode.MoDEPolicy.from_pretrained(policy_dir), precision="float32")
    env = MetaWorldTask(MT10[0])
    obs = env.policy_obs(env.reset(0))
    env.close()
    for _ in range(100):
        fast.predict_action_chunk(obs)
    cur, peak = memory_mb()
    marks = [{"calls": 0, "rss_mb": cur, "peak_rss_mb": peak}]
    t0 = time.perf_counter()
    for i in range(1, n + 1):
        fast.predict_action_chunk(obs)
        if i % max(1, n // 10) == 0:
            cur, peak = memory_mb()
            marks.append({"calls": i, "rss_mb": cur, "peak_rss_mb": peak})
    return {"calls": n, "wall_s": time.perf_counter() - t0, "marks": marks,
            "rss_growth_mb": marks[-1]["rss_mb"] - marks[0]["rss_mb"],
            "peak_growth_mb": marks[-1]["peak_rss_mb"] - marks[0]["peak_rss_mb"]}


def rss_summary(info: dict) -> dict:
    """Per worker and task: resident set at the task's first and last episode. A worker builds
    one simulator per task it meets (~20-45 MB each for Meta-World), so RSS steps up at each new
    task; growth within a task is what a leak would show."""
    by: dict[tuple[int, str], list[float]] = {}
    for e in info["episodes"]:                       # job order: tasks in sequence
        if e.get("worker_pid") is not None:
            by.setdefault((e["worker_pid"], e["task"]), []).append(e["worker_rss_mb"])
    workers: dict[str, dict] = {}
    for (pid, task), rss in by.items():
        w = workers.setdefault(str(pid), {"episodes": 0, "per_task": {}})
        w["episodes"] += len(rss)
        w["per_task"][task] = {"episodes": len(rss), "first_mb": rss[0], "last_mb": rss[-1]}
    for w in workers.values():
        w["max_within_task_growth_mb"] = max(t["last_mb"] - t["first_mb"]
                                             for t in w["per_task"].values())
    return workers


def episodes(policy_dir: str, n: int, out: Path) -> dict:
    per_task = -(-n // len(MT10))
    info = evaluate(policy_dir, "mt10", per_task, seeds=[0], out=out, workers=2, compiled=True)
    return {"episodes": info["aggregate"]["episodes"],
            "failed_with_error": info["aggregate"]["failed_with_error"],
            "success_mean": info["aggregate"]["success_mean"],
            "wall_s": info["aggregate"]["wall_s"], "workers": rss_summary(info)}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--policy", required=True)
    p.add_argument("--episodes", type=int, default=1000)
    p.add_argument("--inferences", type=int, default=10000)
    p.add_argument("--out", default=str(Path(__file__).parent / "results" / "soak.json"))
    args = p.parse_args(argv)
    result = {"torch_threads": torch.get_num_threads(),
              "inference": inferences(args.policy, args.inferences)}
    print(json.dumps(result["inference"], indent=1), flush=True)
    result["evaluation"] = episodes(args.policy, args.episodes, Path("/tmp/mode-soak-eval"))
    print(json.dumps(result["evaluation"], indent=1))
    Path(args.out).write_text(json.dumps(result, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
