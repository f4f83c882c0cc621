"""The loop every scripted-expert collector shares: attempts run in an EpisodePool, successes are
streamed into one HDF5 file, each failure is replaced by an attempt on a new seed (up to
max_attempts per demonstration asked for), and a per-task report is kept."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any, Callable, Iterator

from ..data.hdf5 import write_demos
from .runner import EpisodePool


def check_first_attempt(first_attempt: int, episodes: int, max_attempts: int,
                        seeds_per_task: int) -> None:
    """A collection's attempts first_attempt .. first_attempt + max_attempts * episodes - 1 must
    stay inside the task's seed range: past it they would be another task's seeds."""
    last = first_attempt + max_attempts * episodes
    if first_attempt < 0 or last > seeds_per_task:
        raise ValueError(f"first_attempt={first_attempt}: attempts {first_attempt}..{last - 1} "
                         f"must lie in [0, {seeds_per_task}) (the seeds of one task)")


def collect_episodes(pool: EpisodePool, jobs: list[dict], retry: Callable[[dict, int], dict],
                     episodes: int, out: str | Path, attrs: dict[str, Any],
                     max_attempts: int = 3, progress: bool = True) -> dict[str, Any]:
    """Run `jobs` ({"task", ...}, `episodes` per task) and write the successful ones to `out`.
    `retry(job, attempt)` is the job that replaces a failed one. Returns the summary (also
    written to <out>.json): per task kept / attempts / errors / expert_success_rate."""
    t0 = time.perf_counter()
    report: dict[str, dict[str, Any]] = {}
    for job in jobs:
        report.setdefault(job["task"], {"kept": 0, "attempts": 0, "errors": 0})["attempts"] += 1
        pool.submit(job)
    bar = None
    if progress:
        from ..utils.progress import progress_bar
        bar = progress_bar(len(jobs), "collect")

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
            if error is not None:
                r.setdefault("first_error", error)
            if r["attempts"] < max_attempts * episodes:     # replace the failed attempt
                pool.submit(retry(job, r["attempts"]))
                r["attempts"] += 1

    with pool:
        count = write_demos(out, stream(), attrs=attrs)
    if bar is not None:
        bar.close()
    for r in report.values():
        r["expert_success_rate"] = r["kept"] / max(r["attempts"], 1)
    summary = {"file": str(out), "episodes": count, "tasks": report,
               "expert_success_rate": sum(r["kept"] for r in report.values()) /
               max(sum(r["attempts"] for r in report.values()), 1),
               "wall_s": time.perf_counter() - t0}
    Path(str(out) + ".json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary
