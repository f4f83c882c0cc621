"""Episode factories for the EpisodePool fault tests (imported by spawned workers by name)."""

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
