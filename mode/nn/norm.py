"""RMSNorm: g * x / max(rms(x), eps), learnable gain, no bias."""

from __future__ import annotations

import torch
from torch import Tensor, nn


def rms_normalize(x: Tensor, eps: float) -> Tensor:
    """x / max(rms(x), eps) over the last dimension, without a gain.

    max(rms, eps) = sqrt(max(ms, eps^2)): exact scale invariance for non-tiny inputs, and the
    clamp sits before the sqrt so an all-zero token (e.g. a zero goal) has finite gradients.
    """
    return x * x.pow(2).mean(dim=-1, keepdim=True).clamp_min(eps * eps).rsqrt()


class RMSNorm(nn.Module):
    def __init__(self, dim: int, eps: float = 1e-6):
        super().__init__()
        self.eps = eps
        self.weight = nn.Parameter(torch.ones(dim))

    def forward(self, x: Tensor) -> Tensor:
        return self.weight * rms_normalize(x, self.eps)
