"""The optimisation pieces of training: LR schedule, EMA of the weights, AdamW parameter groups."""

from __future__ import annotations

import math
from typing import Any

import torch
from torch import nn


def lr_factor(step: int, total: int, warmup_frac: float, hold_frac: float) -> float:
    """Multiplier of the base lr at optimizer step `step` (0-based)."""
    warm, hold = int(warmup_frac * total), int(hold_frac * total)
    if step < warm:
        return 0.1 + 0.9 * step / max(warm, 1)
    if step < warm + hold:
        return 1.0
    rest = max(total - warm - hold, 1)
    return 0.5 * (1 + math.cos(math.pi * min(step - warm - hold, rest) / rest))


class EMA:
    """Exponential moving average of the trainable weights; decay warms up as
    1 - (1 + step)^(-2/3), capped at `max_decay`."""

    def __init__(self, model: nn.Module, max_decay: float = 0.9999):
        self.max_decay = max_decay
        self.shadow = {k: v.detach().clone() for k, v in model.state_dict().items()}

    def decay(self, step: int) -> float:
        return min(1 - (1 + step) ** (-2 / 3), self.max_decay)

    @torch.no_grad()
    def update(self, model: nn.Module, step: int) -> None:
        d = self.decay(step)
        for k, v in model.state_dict().items():
            if v.is_floating_point():
                self.shadow[k].mul_(d).add_(v.detach(), alpha=1 - d)
            else:
                self.shadow[k].copy_(v)


# Exempt from weight decay by name as well as by rank: the experts' stacked biases b_in [E, 2H]
# are matrices by shape but biases by role.
NO_DECAY_SUFFIXES = ("bias", "b_in", "pos_emb", "table.weight")


def param_groups(policy: nn.Module, weight_decay: float) -> list[dict[str, Any]]:
    """AdamW groups: matrices and conv kernels decay; biases (stacked ones included), norm
    gains, positional and task embeddings do not."""
    decay, no_decay = [], []
    for name, p in policy.named_parameters():
        if not p.requires_grad:
            continue
        exempt = p.dim() < 2 or name.endswith(NO_DECAY_SUFFIXES)
        (no_decay if exempt else decay).append(p)
    return [{"params": decay, "weight_decay": weight_decay},
            {"params": no_decay, "weight_decay": 0.0}]
