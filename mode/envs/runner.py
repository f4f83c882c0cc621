"""Episodes in parallel worker processes, with crashes and hangs recorded instead of fatal.

A simulator can segfault or loop forever in one episode; evaluation and collection must go on.
`EpisodePool` runs jobs (small dicts) through `fn = factory(**factory_args)` in spawned worker
processes, one job in flight per worker. A job that raises is returned with its error; a worker
that dies (a crash) or exceeds `timeout_s` on one job is killed and replaced, and that job is
returned as failed. Only a factory that cannot start (a policy that does not load) is fatal.

`workers=0` runs jobs in this process (no isolation and no timeout; for debugging).
"""

from __future__ import annotations

import importlib
import multiprocessing as mp
import queue
import time
import traceback
from collections import deque
from typing import Any, Callable, Iterator


class WorkerStartError(RuntimeError):
    """The episode factory failed in a worker before any episode ran."""


def load_factory(path: str) -> Callable[..., Callable[[dict], dict]]:
    module, _, name = path.partition(":")
    return getattr(importlib.import_module(module), name)


def _worker_main(wid: int, factory: str, factory_args: dict, threads: int,
                 inbox: Any, outbox: Any) -> None:
    try:
        import torch
        torch.set_num_threads(threads)
        fn = load_factory(factory)(**factory_args)
    except BaseException as err:                       # report, then exit: nothing can run
        outbox.put(("start-error", wid, None, f"{type(err).__name__}: {err}"))
        return
    outbox.put(("ready", wid, None, None))
    while True:
        item = inbox.get()
        if item is None:
            return
        idx, job = item
        try:
            outbox.put(("done", wid, idx, fn(job)))
        except Exception as err:
            tb = traceback.format_exc(limit=3)
            outbox.put(("error", wid, idx, f"{type(err).__name__}: {err}\n{tb}"))


class _Slot:
    def __init__(self, ctx: Any, wid: int, factory: str, args: dict, threads: int, outbox: Any):
        self.inbox = ctx.Queue()
        self.proc = ctx.Process(target=_worker_main, daemon=True,
                                args=(wid, factory, args, threads, self.inbox, outbox))
        self.proc.start()
        self.job: int | None = None
        self.started = 0.0

    def kill(self) -> None:
        if self.proc.is_alive():
            self.proc.kill()
        self.proc.join(timeout=5)


class EpisodePool:
    """submit(job) -> index; results() yields (index, job, result | None, error | None) as jobs
    finish, including jobs submitted while iterating."""

    def __init__(self, factory: str, factory_args: dict | None = None, workers: int = 2,
                 timeout_s: float = 600.0, threads_per_worker: int = 1):
        self.factory, self.args = factory, dict(factory_args or {})
        self.workers, self.timeout_s, self.threads = workers, timeout_s, threads_per_worker
        self.jobs: list[dict] = []
        self.pending: deque[int] = deque()
        self._local_fn: Callable[[dict], dict] | None = None
        if workers > 0:
            self.ctx = mp.get_context("spawn")        # fork after OpenMP/EGL use is unsafe
            self.outbox = self.ctx.Queue()
            self.slots = {w: self._spawn(w) for w in range(workers)}
            self._next_wid = workers

    def _spawn(self, wid: int) -> _Slot:
        return _Slot(self.ctx, wid, self.factory, self.args, self.threads, self.outbox)

    def submit(self, job: dict) -> int:
        self.jobs.append(job)
        self.pending.append(len(self.jobs) - 1)
        return len(self.jobs) - 1

    def results(self) -> Iterator[tuple[int, dict, Any, str | None]]:
        if self.workers == 0:
            yield from self._results_local()
            return
        finished: set[int] = set()
        ready: set[int] = set()
        while len(finished) < len(self.jobs):
            for wid, slot in self.slots.items():
                if wid in ready and slot.job is None and self.pending:
                    slot.job, slot.started = self.pending.popleft(), time.monotonic()
                    slot.inbox.put((slot.job, self.jobs[slot.job]))
            try:
                kind, wid, idx, payload = self.outbox.get(timeout=0.2)
            except queue.Empty:
                kind = None
            if kind == "start-error":
                self.close()
                raise WorkerStartError(f"episode worker could not start: {payload}")
            if kind == "ready":
                ready.add(wid)
            elif kind in ("done", "error") and wid in self.slots and idx not in finished:
                self.slots[wid].job = None
                finished.add(idx)
                yield (idx, self.jobs[idx], payload if kind == "done" else None,
                       payload if kind == "error" else None)
            for wid, slot in list(self.slots.items()):
                if slot.job is None:
                    # Died before reporting (a spawn that cannot re-import the main script, a
                    # crash while importing): nothing would ever arrive from it.
                    if wid not in ready and kind is None and not slot.proc.is_alive():
                        code = slot.proc.exitcode
                        self.close()
                        raise WorkerStartError(f"episode worker exited with code {code} before "
                                               "it was ready (its stderr says why)")
                    continue
                dead = not slot.proc.is_alive()
                late = time.monotonic() - slot.started > self.timeout_s
                if not (dead or late):
                    continue
                idx = slot.job
                why = (f"worker crashed (exit code {slot.proc.exitcode})" if dead else
                       f"timeout: no result after {self.timeout_s:.0f} s")
                slot.kill()
                ready.discard(wid)
                del self.slots[wid]
                self.slots[self._next_wid] = self._spawn(self._next_wid)
                self._next_wid += 1
                if idx not in finished:
                    finished.add(idx)
                    yield idx, self.jobs[idx], None, why
        self.close()

    def _results_local(self) -> Iterator[tuple[int, dict, Any, str | None]]:
        if self._local_fn is None:
            self._local_fn = load_factory(self.factory)(**self.args)
        while self.pending:
            idx = self.pending.popleft()
            try:
                yield idx, self.jobs[idx], self._local_fn(self.jobs[idx]), None
            except Exception as err:
                yield idx, self.jobs[idx], None, f"{type(err).__name__}: {err}"

    def close(self) -> None:
        if self.workers == 0:
            return
        for slot in self.slots.values():
            if slot.proc.is_alive():
                slot.inbox.put(None)
        for slot in self.slots.values():
            slot.proc.join(timeout=2)
            slot.kill()
        self.slots = {}

    def __enter__(self) -> "EpisodePool":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()
