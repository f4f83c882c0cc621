"""AsyncPolicy: the next action chunk is computed on a background thread while the robot executes
the current one, so the control loop does not stall at every replan.

Timeline (control steps t = 0, 1, ...). Chunk k takes over at step k * n (n = n_action_steps,
the execution horizon); it is computed from the observation of step k * n - lead, so its first
`lead` actions are already in the past when it takes over and it acts with its actions
lead .. lead + n - 1. Chunk 0 is computed from the first observation, and that call waits for it.
With lead = 0 and join "switch" the runner gives exactly the synchronous policy's actions.

How chunks meet (`join`), for the action of step t among the chunks that cover t:
- "switch": the newest chunk's action;
- "ensemble": ACT's temporal ensembling: a weighted mean over every chunk that covers t with
  weights exp(-m * i), i = 0 for the oldest (m = `ensemble_decay`; ACT uses 0.01);
- "blend": a linear cross-fade over the first `overlap` steps after a takeover,
  (1 - a) * previous + a * newest with a = (j + 1) / (overlap + 1) at the j-th step;
- "rtc": real-time chunking: each chunk is computed knowing the actions the robot executes
  meanwhile. The request passes the current chunk's remaining actions (prev_chunk_left_over)
  and inference_delay d, the number of control steps the computation takes: at least `lead`,
  and the most any chunk so far took to arrive (measured in control steps), capped at
  n_action_steps. The new chunk's first d actions continue the current chunk (inpainting,
  mode.diffusion.rtc) and it switches in at its takeover. Needs d <= n_action_steps <= chunk - d
  (LeRobot's rule); the policy must support it (supports_rtc()). A policy in the trained form
  pins at most its rtc_prefix_steps actions (lead may not exceed them).

A chunk that is not ready when it should take over (`on_late`): "continue" keeps executing the
previous chunk (whose actions reach further than its horizon) and hands over when the new one
arrives, waiting only when no chunk has an action left (for robots); "wait" blocks at the
takeover (for reproducible evaluation: every chunk then acts as if it took exactly `lead` steps).
"""

from __future__ import annotations

import math
import threading
import time
import weakref
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor

from ..diffusion.sampling import nonfinite_rows

JOINS = ("switch", "ensemble", "blend", "rtc")
ON_LATE = ("continue", "wait")


class AsyncPolicyError(RuntimeError):
    """Computing a chunk failed on the background thread (the cause is chained)."""


@dataclass
class _Chunk:
    start: int        # the control step of the observation it was computed from
    takeover: int     # the first step it acts
    actions: Tensor   # [..., T, action_dim]

    def covers(self, t: int) -> bool:
        return self.takeover <= t < self.start + self.actions.shape[-2]

    def at(self, t: int) -> Tensor:
        return self.actions[..., t - self.start, :]


def check_finite_observation(obs: dict[str, Any]) -> None:
    """Raise ValueError naming the key (and the batch index of a batched value) where a float
    array or tensor of `obs` holds NaN or inf."""
    if not isinstance(obs, dict):
        raise ValueError(f"observation: expected a dict, got {type(obs).__name__}")
    for key, v in obs.items():
        if isinstance(v, np.ndarray) and v.dtype.kind == "f":
            v = torch.from_numpy(v)
        if not isinstance(v, Tensor) or not v.is_floating_point() or v.dim() == 0:
            continue
        rows = nonfinite_rows(v)
        if rows:
            where = f" at batch index {rows if len(rows) > 1 else rows[0]}" if v.dim() > 1 else ""
            raise ValueError(f"{key}: contains NaN or inf{where}")


def _snapshot(obs: dict[str, Any]) -> dict[str, Any]:
    """A copy the caller may overwrite: simulators reuse their observation arrays."""
    copy = lambda v: v.clone() if isinstance(v, Tensor) else \
        v.copy() if isinstance(v, np.ndarray) else list(v) if isinstance(v, list) else v  # noqa: E731
    return {k: copy(v) for k, v in obs.items()}


def _config(policy: Any) -> Any:
    """The sampling settings of a MoDEPolicy or of a compiled policy."""
    cfg = getattr(policy, "config", None)
    if cfg is None or not hasattr(cfg, "model"):
        raise ValueError(f"AsyncPolicy: {type(policy).__name__} is not a policy (expected a "
                         "MoDEPolicy or mode.compile_cached(policy))")
    return cfg


class AsyncPolicy:
    """select_action over chunks computed ahead on one background thread (see the module
    docstring for the timeline and the joining modes).

    policy: a MoDEPolicy or compile_cached(policy) (anything with predict_action_chunk(obs) and
    a policy config). n_action_steps: the execution horizon (default: the policy's, capped at
    chunk - lead). lead: how many steps before a takeover the next chunk is requested (1 ..
    chunk - n_action_steps; 0 computes synchronously). Thread-safe; reset() between episodes;
    close() (or `with AsyncPolicy(...)`) stops the thread.
    """

    def __init__(self, policy: Any, n_action_steps: int | None = None, lead: int = 1,
                 join: str = "switch", overlap: int = 2, ensemble_decay: float = 0.01,
                 on_late: str = "continue"):
        cfg = _config(policy)
        T = cfg.model.action_horizon
        isint = lambda v: isinstance(v, int) and not isinstance(v, bool)  # noqa: E731
        if not isint(lead) or not 0 <= lead < T:
            raise ValueError(f"lead={lead!r}: must be an int in [0, {T - 1}] (chunk {T})")
        n = min(cfg.n_action_steps, T - lead) if n_action_steps is None else n_action_steps
        if not isint(n) or n < 1 or lead + n > T:
            raise ValueError(f"n_action_steps={n!r}: need 1 <= n_action_steps and lead + "
                             f"n_action_steps <= chunk ({lead} + {n} > {T})")
        if join not in JOINS:
            raise ValueError(f"join={join!r}: must be one of {JOINS}")
        if getattr(cfg, "replan_on_switch", None):
            raise ValueError(f"replan_on_switch={cfg.replan_on_switch}: replanning when an action "
                             "switches is the synchronous action queue's (select_action); "
                             "AsyncPolicy computes its chunks ahead; clear it in the config")
        if on_late not in ON_LATE:
            raise ValueError(f"on_late={on_late!r}: must be one of {ON_LATE}")
        if join == "blend" and (not isint(overlap) or overlap < 1 or lead + n + overlap > T):
            raise ValueError(f"overlap={overlap!r}: blending needs 1 <= overlap and lead + "
                             f"n_action_steps + overlap <= chunk ({T}): the previous chunk must "
                             "reach the end of the cross-fade")
        if join == "rtc":
            supports = getattr(policy, "supports_rtc", None)
            if not callable(supports) or not supports():
                raise ValueError(f"join='rtc': {type(policy).__name__} does not support real-time "
                                 "chunking (supports_rtc)")
            if not lead <= n <= T - lead:
                raise ValueError(f"join='rtc' needs lead <= n_action_steps <= chunk - lead (a new "
                                 f"chunk continues {lead} actions of the previous one and must "
                                 f"reach past its own execution), got lead={lead}, "
                                 f"n_action_steps={n}, chunk={T}")
            most = getattr(cfg, "rtc_prefix_steps", 0)     # the trained form's longest prefix
            if most and lead > most:
                raise ValueError(f"join='rtc': lead={lead} exceeds the {most} prefix actions this "
                                 "policy was trained with (MoDEConfig.rtc_prefix_steps)")
        if join == "ensemble" and not (isinstance(ensemble_decay, (int, float))
                                       and math.isfinite(ensemble_decay) and ensemble_decay >= 0):
            raise ValueError(f"ensemble_decay={ensemble_decay!r}: must be a finite number >= 0")
        self.policy = policy
        self.chunk, self.n_action_steps, self.lead = T, n, lead
        self.join, self.overlap, self.ensemble_decay, self.on_late = \
            join, overlap, float(ensemble_decay), on_late
        self._lock = threading.RLock()
        self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="mode-async")
        # Stops the thread if the runner is dropped without close() (and at interpreter exit).
        self._finalizer = weakref.finalize(self, self._executor.shutdown, wait=True,
                                           cancel_futures=True)
        self._pending: tuple[Future, int, int] | None = None
        self.reset()

    @property
    def config(self) -> Any:
        """The wrapped policy's configuration."""
        return _config(self.policy)

    # ---- life cycle ----------------------------------------------------------------------
    def reset(self) -> None:
        """Forget the chunks of the previous episode (a chunk still being computed is awaited
        and dropped)."""
        with self._lock:
            self._drop_pending()
            self._t = 0
            self._next_takeover = 0
            self._chunks: list[_Chunk] = []
            self._error: BaseException | None = None
            self.stalls = 0          # steps whose action waited for the background thread
            self.stall_s = 0.0
            self.arrival_steps: list[int] = []   # control steps each chunk took to arrive
            self.rtc_delays: list[int] = []      # the inference_delay each rtc request passed
            self.seam = False        # the last action came from a newer chunk than the one before
            self._last_chunk: "_Chunk | None" = None

    def close(self) -> None:
        """Stop the background thread; the runner cannot be used afterwards."""
        with self._lock:
            if not self._finalizer.alive:
                return
            self._drop_pending()
            self._finalizer()

    def __enter__(self) -> "AsyncPolicy":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def _drop_pending(self) -> None:
        if self._pending is not None:
            future = self._pending[0]
            if not future.cancel():
                future.exception()           # wait; its result or error belongs to no one now
            self._pending = None

    # ---- the control step ----------------------------------------------------------------
    @torch.no_grad()
    def select_action(self, obs: dict[str, Any]) -> Tensor:
        """The action of this control step ([B, action_dim], or [action_dim] for an unbatched
        observation); requests the next chunk when it is due. Raises ValueError for NaN / inf
        in the observation and AsyncPolicyError when the background computation failed."""
        with self._lock:
            if not self._finalizer.alive:
                raise RuntimeError("AsyncPolicy: closed; create a new runner")
            if self._error is not None:
                raise AsyncPolicyError("AsyncPolicy: an earlier chunk failed; call reset() "
                                       "before using the runner again") from self._error
            check_finite_observation(obs)
            t = self._t
            if self._pending is None and t >= self._next_takeover - self.lead:
                takeover = max(self._next_takeover, t)
                future = self._executor.submit(self.policy.predict_action_chunk, _snapshot(obs),
                                               **self._rtc_arguments(t))
                self._pending = (future, t, takeover)
                self._next_takeover = takeover + self.n_action_steps
            self._collect(t)
            live = [c for c in self._chunks if c.covers(t)]     # oldest first
            action = self._action(t, live)
            self.seam = self._last_chunk is not None and live[-1] is not self._last_chunk
            self._last_chunk = live[-1]
            self._chunks = [c for c in self._chunks if c.start + self.chunk > t + 1]
            self._t = t + 1
            return action

    def _collect(self, t: int) -> None:
        """Move a finished chunk into the plan; wait for it when it is due ("wait") or when no
        chunk has an action for step t."""
        if self._pending is None:
            return
        future, start, takeover = self._pending
        due = self.on_late == "wait" and t >= takeover
        starving = not any(c.covers(t) for c in self._chunks)
        if not (future.done() or due or starving):
            return
        if not future.done():
            t0 = time.perf_counter()
            future.exception()
            self.stalls += 1
            self.stall_s += time.perf_counter() - t0
        self._pending = None
        err = future.exception()
        if err is not None:
            self._error = err
            raise AsyncPolicyError(f"AsyncPolicy: computing the chunk for control step {start} "
                                   f"failed on the background thread: {type(err).__name__}: "
                                   f"{err}") from err
        actions = future.result()
        self.arrival_steps.append(t - start)
        self._chunks.append(_Chunk(start, max(takeover, t), actions))

    def _rtc_arguments(self, t: int) -> dict[str, Any]:
        """join='rtc': the remaining actions of the newest chunk covering step t and the delay
        to pin (see the module docstring); {} otherwise and for the first chunk."""
        if self.join != "rtc":
            return {}
        live = [c for c in self._chunks if c.covers(t)]     # the chunk _action(t) executes
        if not live:
            return {}
        left = live[-1].actions[..., t - live[-1].start:, :].clone()
        measured = max(self.arrival_steps, default=0)
        delay = min(max(self.lead, measured), self.n_action_steps, left.shape[-2])
        # The trained form knows prefixes up to its training's longest: pin that many at most
        # (the actions up to the takeover still come from the executing chunk).
        most = getattr(self.policy.config, "rtc_prefix_steps", 0)
        delay = min(delay, most) if most else delay
        self.rtc_delays.append(delay)
        return {"inference_delay": delay, "prev_chunk_left_over": left}

    def _action(self, t: int, live: list[_Chunk]) -> Tensor:
        """The action of step t from the chunks that cover it (`live`, oldest first)."""
        newest = live[-1]
        if self.join in ("switch", "rtc") or len(live) == 1:
            return newest.at(t).clone()
        if self.join == "ensemble":
            w = torch.exp(-self.ensemble_decay * torch.arange(len(live), dtype=torch.float64))
            w = (w / w.sum()).tolist()
            return sum(wi * c.at(t) for wi, c in zip(w, live))
        j = t - newest.takeover
        if j >= self.overlap:
            return newest.at(t).clone()
        a = (j + 1) / (self.overlap + 1)
        return (1 - a) * live[-2].at(t) + a * newest.at(t)
