"""How many threads the native kernels of a cached sampling step use: all of torch's while the
calling thread gets its CPU, one while other processes starve it.

Why: OpenMP threads wait for each other at every barrier (a few per block). When other processes
keep the cores busy, one of our threads is often descheduled, and each barrier then costs the
others an OS time slice (milliseconds) instead of microseconds. Measured on a 2-core machine with
a 2-thread training job beside it, the small preset's 10-step chunk took 190-2190 ms on 2 threads
against 70-115 ms on 1 (41 ms on 2 threads when idle). The sign is cheap to read: the calling
thread's CPU time over its wall time, about 1.0 when it runs freely and about 0.5 when it shares
its core. The count never changes the native kernels' results (each output is computed by one
job whatever the thread count).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager

import torch


class ThreadGovernor:
    """Chooses the thread count of each call from the CPU share of the calls before it.

    `threads="auto"`: torch.get_num_threads(); after a window (at least `window_s` of wall time) in which the calling thread ran less than
    `min_share` of the time, one thread, with a probe of the full count after `probe_after`
    windows (doubling up to `max_probe_after` after each failed probe). An int pins the count.
    `with governor.measure() as n:` gives the count for one call and records its wall and CPU
    time. Nothing global changes: the count is passed to the native kernels.
    """

    def __init__(self, threads: int | str = "auto", min_share: float = 0.8,
                 window_s: float = 0.02, probe_after: int = 8, max_probe_after: int = 256,
                 wall_clock: Callable[[], float] = time.perf_counter,
                 cpu_clock: Callable[[], float] = time.thread_time):
        if threads != "auto" and (isinstance(threads, bool) or not isinstance(threads, int)
                                  or threads < 1):
            raise ValueError(f"threads={threads!r}: must be 'auto' or a positive int")
        if not 0.0 < min_share <= 1.0:
            raise ValueError(f"min_share={min_share}: must be in (0, 1]")
        if window_s <= 0 or probe_after < 1 or max_probe_after < probe_after:
            raise ValueError("window_s must be > 0 and 1 <= probe_after <= max_probe_after")
        self.fixed = None if threads == "auto" else threads
        self.min_share, self.window_s = min_share, window_s
        self.probe_after, self.max_probe_after = probe_after, max_probe_after
        self._wall_clock, self._cpu_clock = wall_clock, cpu_clock
        self.serial = False          # True while starved: one thread until the next probe
        self.switches = 0            # times the count dropped to one
        self.last_share: float | None = None
        self._wait, self._countdown, self._probing = probe_after, 0, False
        self._wall = self._cpu = 0.0

    def threads(self) -> int:
        """The count for the next call."""
        if self.fixed is not None:
            return self.fixed
        return 1 if self.serial else torch.get_num_threads()

    def record(self, wall: float, cpu: float, threads: int) -> None:
        """Account one call that ran on `threads`; at the end of each window decide the count
        for the next calls. Calls on one thread only count towards the next probe."""
        if self.fixed is not None or (threads == 1 and not self.serial):
            return
        self._wall += wall
        self._cpu += cpu
        if self._wall < self.window_s:
            return
        share, self._wall, self._cpu = self._cpu / self._wall, 0.0, 0.0
        self.last_share = share
        if self.serial:
            self._countdown -= 1
            if self._countdown <= 0:
                self.serial, self._probing = False, True     # try the full count next window
        elif share < self.min_share:
            # Starved on the full count: one thread, for longer after each failed probe.
            self._wait = min(2 * self._wait, self.max_probe_after) if self._probing \
                else self.probe_after
            self.serial, self._countdown, self._probing = True, self._wait, False
            self.switches += 1
        else:
            self._probing = False                        # the full count runs freely again

    @contextmanager
    def measure(self) -> Iterator[int]:
        n = self.threads()
        wall, cpu = self._wall_clock(), self._cpu_clock()
        try:
            yield n
        finally:
            self.record(self._wall_clock() - wall, self._cpu_clock() - cpu, n)

    def state(self) -> dict:
        return {"serial": self.serial, "switches": self.switches, "last_share": self.last_share}
