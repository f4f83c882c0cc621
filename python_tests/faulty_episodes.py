"""Episode factories for the EpisodePool fault tests and the evaluation journal tests (imported by
spawned workers by name)."""

from __future__ import annotations

import os
import signal
import time


def make_faulty(delay: float = 0.0):
    def episode(job: dict) -> dict:
        kind = job["kind"]
        if kind == "raise":
            raise RuntimeError("simulator exploded")
        if kind == "crash":
            os.kill(os.getpid(), signal.SIGSEGV)
        if kind == "hang":
            time.sleep(3600)
        if kind == "unpicklable":
            return {"value": lambda: None}
        time.sleep(delay)
        return {"value": job["value"] * 2, "pid": os.getpid()}
    return episode


def make_broken():
    raise FileNotFoundError("no policy here")


def make_dying():
    os._exit(3)            # as a worker whose spawn cannot import the main script does


def make_stuck():
    time.sleep(3600)       # as a factory waiting on a lock or a device that never frees


def make_scored(marks: str, policy: str | None = None):
    """Episodes whose outcome is a function of the layout seed (`policy`, a folder, is only
    fingerprinted by the evaluation journal), each run leaving a file in `marks`
    (which episodes actually ran); the file `marks`/interrupt makes episode 3 of the task it names
    (of any task when empty) raise KeyboardInterrupt once, as a process stopped mid-evaluation."""
    from pathlib import Path
    folder = Path(marks)

    def episode(job: dict) -> dict:
        stop = folder / "interrupt"
        if job["episode"] == 3 and stop.exists() and stop.read_text() in ("", job["task"]):
            stop.unlink()
            raise KeyboardInterrupt
        (folder / f"ran-{job['task']}-{job['episode']}").touch()
        return {"success": job["layout_seed"] % 3 == 0, "length": 10 + job["layout_seed"] % 7,
                "wall_s": 0.0, "step_ms_mean": None, "replans": 1, "replan_ms": [1.0],
                "step_ms": [0.5, 0.5], "replan_ms_median": 1.0, "sum_reward": float(job["episode"]),
                "max_reward": 1.0, "seam_jump": None, "inner_jump": None, "video": None}
    return episode
