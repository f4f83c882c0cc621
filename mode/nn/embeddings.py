"""Noise embedding: the map from EDM's c_noise = ln(sigma)/4 to a D-dim vector e(sigma)."""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn


class NoiseEmbedding(nn.Module):
    """affine (paper): e = W2 (w1 c + b1), Linear(1, D) then Linear(D, D, no bias), no
    nonlinearity. fourier: e = W2 [cos(2 pi f c), sin(2 pi f c)] with fixed f ~ N(0, 16)."""

    def __init__(self, dim: int, kind: str = "affine"):
        super().__init__()
        self.kind = kind
        if kind == "affine":
            self.inp = nn.Linear(1, dim)
        else:
            self.register_buffer("freqs", torch.randn(dim // 2) * 16.0)
        self.out = nn.Linear(dim, dim, bias=False)

    def forward(self, c_noise: Tensor) -> Tensor:
        """c_noise [B] -> e [B, D]."""
        c = c_noise.reshape(-1, 1).to(self.out.weight.dtype)
        if self.kind == "affine":
            h = self.inp(c)
        else:
            phase = 2 * math.pi * c * self.freqs
            h = torch.cat([phase.cos(), phase.sin()], dim=-1)
        return self.out(h)
