"""The action queue: select_action over predicted chunks, n_action_steps actions per replan."""

from __future__ import annotations

from collections import deque
from typing import Any

import torch
from torch import Tensor


class ActionQueue:
    """select_action over predicted chunks: executes n_action_steps actions, then replans.

    Subclasses set `n_action_steps` and implement predict_action_chunk."""

    n_action_steps: int

    def reset(self) -> None:
        """Forget the queued actions (call between episodes)."""
        self._queue: deque[Tensor] = deque()
        self._started = False
        self.seam = False

    @torch.no_grad()
    def select_action(self, obs: dict[str, Any]) -> Tensor:
        """[B, action_dim] ([action_dim] for an unbatched observation): the next action of the
        current chunk; replans when the queue empties. `seam` says whether this action is the
        first of a new chunk after an action of another (a chunk boundary the robot crosses)."""
        self.seam = not self._queue and self._started
        if not self._queue:
            chunk = self.predict_action_chunk(obs)            # [B, T, A] or [T, A]
            self._queue.extend(chunk[..., : self.n_action_steps, :].unbind(dim=-2))
        self._started = True
        return self._queue.popleft()

    def predict_action_chunk(self, obs: dict[str, Any], noise: Tensor | None = None) -> Tensor:
        raise NotImplementedError
