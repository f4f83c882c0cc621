"""lerobot-eval's eval_info ("per_task", "per_group", "overall") from mode's episode records.

LeRobot (lerobot/scripts/lerobot_eval.py, 0.4-0.6) writes
  per_task:  [{"task_group", "task_id", "metrics": {"sum_rewards", "max_rewards", "successes",
              "video_paths"}}]
  per_group: {group: {"avg_sum_reward", "avg_max_reward", "pc_success", "n_episodes",
              "video_paths"}}
  overall:   {"avg_sum_reward", "avg_max_reward", "pc_success", "n_episodes", "eval_s",
              "eval_ep_s", "video_paths"}
Here the group is the benchmark ("metaworld", "libero_object", ...) and task_id the task's
position in the evaluated task list; a task's name is kept in "task" beside them. Where LeRobot
writes NaN (no episodes, no rewards), these write null: the files are strict JSON.
"""

from __future__ import annotations

import json
import math
from typing import Any


def _mean(xs: list) -> float | None:
    xs = [float(x) for x in xs if x is not None]
    return sum(xs) / len(xs) if xs else None


def _aggregate(eps: list[dict]) -> dict[str, Any]:
    success = _mean([bool(e["success"]) for e in eps])
    return {"avg_sum_reward": _mean([e.get("sum_reward") for e in eps]),
            "avg_max_reward": _mean([e.get("max_reward") for e in eps]),
            "pc_success": None if success is None else 100.0 * success,
            "n_episodes": len(eps),
            "video_paths": [e["video"] for e in eps if e.get("video")]}


def lerobot_eval_info(episodes: list[dict], tasks: list[str], group: str,
                      eval_s: float) -> dict[str, Any]:
    per_task = []
    for i, task in enumerate(tasks):
        mine = [e for e in episodes if e["task"] == task]
        per_task.append({"task_group": group, "task_id": i, "task": task, "metrics": {
            "sum_rewards": [e.get("sum_reward") for e in mine],
            "max_rewards": [e.get("max_reward") for e in mine],
            "successes": [bool(e["success"]) for e in mine],
            "video_paths": [e["video"] for e in mine if e.get("video")]}})
    overall = _aggregate(episodes)
    overall.update(eval_s=eval_s, eval_ep_s=eval_s / max(1, len(episodes)))
    return {"per_task": per_task, "per_group": {group: _aggregate(episodes)}, "overall": overall}


def _nan_to_none(x: Any) -> Any:
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, dict):
        return {k: _nan_to_none(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_nan_to_none(v) for v in x]
    return x


def strict_json(obj: Any) -> str:
    """JSON with every NaN or infinity written as null (json.dumps would write bare NaN)."""
    return json.dumps(_nan_to_none(obj), indent=2, allow_nan=False)
