"""RMSNorm: g * x / max(rms(x), eps), learnable gain, no bias."""

from __future__ import annotations

import torch
from torch import Tensor, nn


class RMSNorm(nn.Module):
    def __init__(self, dim: int, eps: float = 1e-6):
        super().__init__()
        self.eps = eps
        self.weight = nn.Parameter(torch.ones(dim))

    def forward(self, x: Tensor) -> Tensor:
        # max(rms, eps) rather than sqrt(ms + eps): exact scale invariance for non-tiny inputs.
        rms = x.pow(2).mean(dim=-1, keepdim=True).sqrt().clamp_min(self.eps)
        return self.weight * (x / rms)
