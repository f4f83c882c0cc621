"""Causal multi-head self-attention with qk-norm over the MoDE token sequence."""

from __future__ import annotations

import torch.nn.functional as F
from torch import Tensor, nn

from .norm import RMSNorm


class CausalSelfAttention(nn.Module):
    """q/k/v projections with bias, output projection without bias, RMSNorm on q and k per head.

    Causal over the token order [noise][goal][obs..][actions..]: token i attends to tokens <= i.
    """

    def __init__(self, dim: int, n_heads: int, attn_dropout: float, eps: float):
        super().__init__()
        self.n_heads = n_heads
        self.head_dim = dim // n_heads
        self.qkv = nn.Linear(dim, 3 * dim, bias=True)
        self.proj = nn.Linear(dim, dim, bias=False)
        self.q_norm = RMSNorm(self.head_dim, eps)
        self.k_norm = RMSNorm(self.head_dim, eps)
        self.attn_dropout = attn_dropout

    def forward(self, x: Tensor) -> Tensor:
        """x [B, T, D] -> [B, T, D]."""
        B, T, D = x.shape
        q, k, v = self.qkv(x).view(B, T, 3, self.n_heads, self.head_dim).unbind(dim=2)
        q = self.q_norm(q).transpose(1, 2)  # [B, H, T, hd]
        k = self.k_norm(k).transpose(1, 2)
        v = v.transpose(1, 2)
        y = F.scaled_dot_product_attention(
            q, k, v, is_causal=True, dropout_p=self.attn_dropout if self.training else 0.0)
        return self.proj(y.transpose(1, 2).reshape(B, T, D))
