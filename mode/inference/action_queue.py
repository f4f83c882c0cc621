"""The action queue: select_action over predicted chunks, n_action_steps actions per replan."""

from __future__ import annotations

from collections import deque
from typing import Any

import torch
from torch import Tensor


class ActionQueue:
    """select_action over predicted chunks: executes n_action_steps actions, then replans.

    Subclasses set `n_action_steps`, `replan_dims` and `switch_age` (PolicyConfig's
    replan_on_switch, may be empty, and replan_switch_age) and implement predict_action_chunk
    and, when replan_dims is not empty, switch_midpoint."""

    n_action_steps: int
    replan_dims: tuple[int, ...] = ()
    switch_age: int = 0

    def reset(self) -> None:
        """Forget the queued actions (call between episodes)."""
        self._queue: deque[Tensor] = deque()
        self._last: Tensor | None = None  # the action executed last (None: none yet)
        self._index = 0                  # the next queued action's index in its chunk
        self.seam = False
        self.switch_replans = 0          # replans forced by replan_dims since the reset

    @torch.no_grad()
    def select_action(self, obs: dict[str, Any]) -> Tensor:
        """[B, action_dim] ([action_dim] for an unbatched observation): the next action of the
        current chunk; replans when the queue empties, or early when the next queued action
        switches one of `replan_dims` and comes later than index `switch_age` of its chunk (see
        PolicyConfig.replan_on_switch; in a batch, a switch in any sample replans all). `seam`
        says whether this action is the first of a new chunk after an action of another (a
        chunk boundary the robot crosses)."""
        if self._queue and self.replan_dims and self._index > self.switch_age and \
                self._switches(self._last, self._queue[0], obs):
            self._queue.clear()
            self.switch_replans += 1
        self.seam = not self._queue and self._last is not None
        if not self._queue:
            chunk = self.predict_action_chunk(obs)            # [B, T, A] or [T, A]
            self._queue.extend(chunk[..., : self.n_action_steps, :].unbind(dim=-2))
            self._index = 0
        self._index += 1
        self._last = self._queue.popleft()
        return self._last

    def _switches(self, last: Tensor, nxt: Tensor, obs: dict[str, Any]) -> bool:
        """Whether `nxt` puts a dimension of replan_dims on the other side of its midpoint."""
        mid = self.switch_midpoint(obs)[..., : nxt.shape[-1]]
        dims = list(self.replan_dims)
        return bool(((last[..., dims] >= mid[..., dims]) !=
                     (nxt[..., dims] >= mid[..., dims])).any())

    def switch_midpoint(self, obs: dict[str, Any]) -> Tensor:
        """[A] or [B, A]: the middle of each action dimension's range, in the units the
        actions leave the policy in (one side of it is open, the other closed)."""
        raise NotImplementedError

    def predict_action_chunk(self, obs: dict[str, Any], noise: Tensor | None = None) -> Tensor:
        raise NotImplementedError
