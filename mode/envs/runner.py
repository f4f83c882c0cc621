"""Episodes in parallel worker processes, with crashes and hangs recorded instead of fatal.

A simulator can segfault or loop forever in one episode; evaluation and collection must go on.
`EpisodePool` runs jobs (small dicts) through `fn = factory(**factory_args)` in spawned worker
processes, one job in flight per worker. A job that raises is returned with its error; a worker
that dies (a crash) or exceeds `timeout_s` on one job is killed and replaced, and that job is
returned as failed; a job whose worker died before it began the job is queued again, once.
Only a factory that cannot start (a policy that does not load, a worker that exits or is not
ready within `start_timeout_s`) is fatal.

Each worker talks to the pool over its own pipe, written synchronously. A shared result queue
would not survive a crash: a worker killed while its queue feeder holds the queue's write lock
leaves that lock taken forever, and every other worker then blocks on its next result.

`workers=0` runs jobs in this process (no isolation and no timeout; for debugging).
"""

from __future__ import annotations

import importlib
import multiprocessing as mp
import time
import traceback
from collections import deque
from multiprocessing.connection import wait
from typing import Any, Callable, Iterator


class WorkerStartError(RuntimeError):
    """The episode factory failed in a worker before any episode ran."""


def load_factory(path: str) -> Callable[..., Callable[[dict], dict]]:
    module, _, name = path.partition(":")
    return getattr(importlib.import_module(module), name)


def _worker_main(factory: str, factory_args: dict, threads: int, conn: Any) -> None:
    try:
        import torch
        torch.set_num_threads(threads)
        fn = load_factory(factory)(**factory_args)
    except BaseException as err:                       # report, then exit: nothing can run
        conn.send(("start-error", None, f"{type(err).__name__}: {err}"))
        return
    conn.send(("ready", None, None))
    while True:
        try:
            item = conn.recv()
        except EOFError:                               # the pool is gone
            return
        if item is None:
            return
        idx, job = item
        conn.send(("started", idx, None))
        try:
            reply = ("done", idx, fn(job))
        except Exception as err:
            reply = ("error", idx, f"{type(err).__name__}: {err}\n{traceback.format_exc(limit=3)}")
        try:
            conn.send(reply)                           # pickles first: a failure sends nothing
        except Exception as err:
            conn.send(("error", idx, f"result could not be sent: {type(err).__name__}: {err}"))


class _Slot:
    """One worker process, its end of the pipe, and the job it is running."""

    def __init__(self, ctx: Any, factory: str, args: dict, threads: int):
        self.conn, child = ctx.Pipe(duplex=True)
        self.proc = ctx.Process(target=_worker_main, daemon=True,
                                args=(factory, args, threads, child))
        self.proc.start()
        child.close()                                  # so the worker's death reads as EOF here
        self.ready = False
        self.job: int | None = None
        self.started = False                           # the worker acknowledged self.job
        self.since = time.monotonic()                  # spawn time, then the current job's start

    def send_job(self, idx: int, job: dict) -> None:
        self.job, self.since, self.started = idx, time.monotonic(), False
        try:
            self.conn.send((idx, job))
        except OSError:                                # died meanwhile: found dead below
            pass

    def receive(self) -> list[tuple]:
        """Every message waiting on the pipe; stops at end of file (the worker has exited)."""
        out = []
        try:
            while self.conn.poll():
                out.append(self.conn.recv())
        except (EOFError, OSError):
            self.proc.join(timeout=5)
        return out

    def kill(self) -> None:
        if self.proc.is_alive():
            self.proc.kill()
        self.proc.join(timeout=5)
        self.conn.close()


class EpisodePool:
    """submit(job) -> index; results() yields (index, job, result | None, error | None) as jobs
    finish, including jobs submitted while iterating."""

    def __init__(self, factory: str, factory_args: dict | None = None, workers: int = 2,
                 timeout_s: float = 600.0, threads_per_worker: int = 1,
                 start_timeout_s: float = 600.0):
        self.factory, self.args = factory, dict(factory_args or {})
        self.workers, self.timeout_s, self.threads = workers, timeout_s, threads_per_worker
        self.start_timeout_s = start_timeout_s
        self.jobs: list[dict] = []
        self.pending: deque[int] = deque()
        self.requeued: set[int] = set()
        self._local_fn: Callable[[dict], dict] | None = None
        self.slots: list[_Slot] = []
        if workers > 0:
            self.ctx = mp.get_context("spawn")        # fork after OpenMP/EGL use is unsafe
            self.slots = [self._spawn() for _ in range(workers)]

    def _spawn(self) -> _Slot:
        return _Slot(self.ctx, self.factory, self.args, self.threads)

    def submit(self, job: dict) -> int:
        self.jobs.append(job)
        self.pending.append(len(self.jobs) - 1)
        return len(self.jobs) - 1

    def results(self) -> Iterator[tuple[int, dict, Any, str | None]]:
        if self.workers == 0:
            yield from self._results_local()
            return
        finished: set[int] = set()
        while len(finished) < len(self.jobs):
            for slot in self.slots:
                if slot.ready and slot.job is None and self.pending and slot.proc.is_alive():
                    idx = self.pending.popleft()
                    slot.send_job(idx, self.jobs[idx])
            wait([s.conn for s in self.slots] + [s.proc.sentinel for s in self.slots], 0.2)
            events: list[tuple[int, Any, str | None]] = []
            for slot in list(self.slots):
                for kind, idx, payload in slot.receive():
                    if kind == "start-error":
                        self.close()
                        raise WorkerStartError(f"episode worker could not start: {payload}")
                    if kind == "ready":
                        slot.ready, slot.since = True, time.monotonic()
                    elif kind == "started":
                        slot.started = slot.started or idx == slot.job
                    elif idx == slot.job:
                        slot.job = None
                        events.append((idx, payload if kind == "done" else None,
                                       payload if kind == "error" else None))
                why = self._check(slot)
                if why is None:
                    continue
                lost, ran = slot.job, slot.started
                slot.kill()
                self.slots[self.slots.index(slot)] = self._spawn()
                if lost is not None and not ran and lost not in self.requeued:
                    # It died before it began this job (while idle, or as the job arrived):
                    # the job never ran, so it runs again, once.
                    self.requeued.add(lost)
                    self.pending.appendleft(lost)
                elif lost is not None:
                    events.append((lost, None, why if ran else f"{why} before it began the job"))
            for idx, result, error in events:
                if idx not in finished:
                    finished.add(idx)
                    yield idx, self.jobs[idx], result, error
        self.close()

    def _check(self, slot: _Slot) -> str | None:
        """Why this worker must be replaced (None: it is fine); raises if it never started."""
        age = time.monotonic() - slot.since
        if not slot.ready:
            if slot.proc.exitcode is not None:
                # A spawn that cannot re-import the main script, a crash while importing:
                # nothing would ever arrive from it, and its replacement would fail alike.
                code = slot.proc.exitcode
                self.close()
                raise WorkerStartError(f"episode worker exited with code {code} before it was "
                                       "ready (its stderr says why)")
            if age > self.start_timeout_s:
                self.close()
                raise WorkerStartError(f"episode worker not ready after {self.start_timeout_s:.0f}"
                                       " s (the factory is stuck: its stderr may say why)")
            return None
        if slot.proc.exitcode is not None:
            return f"worker crashed (exit code {slot.proc.exitcode})"
        if slot.job is not None and age > self.timeout_s:
            return f"timeout: no result after {self.timeout_s:.0f} s"
        return None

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
        for slot in self.slots:
            if slot.proc.is_alive():
                try:
                    slot.conn.send(None)
                except OSError:
                    pass
        for slot in self.slots:
            slot.proc.join(timeout=2)
            slot.kill()
        self.slots = []

    def __enter__(self) -> "EpisodePool":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()
