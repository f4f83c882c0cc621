"""SwiGLU experts stored as one stacked bank, with the loop-over-experts dispatch and the fused form.

Expert e: y = (value * SiLU(gate)) W_out[e]^T with [value | gate] = x W_in[e]^T + b_in[e],
hidden = mlp_ratio * D; 12 D^2 + 8 D parameters at mlp_ratio 4. The stacked layout (PyTorch
Linear convention, out x in) is what the native kernels read in place.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn


def swiglu_reference(x: Tensor, w_in: Tensor, b_in: Tensor, w_out: Tensor, ids: Tensor,
                     weights: Tensor) -> Tensor:
    """Fused composite MLP of the chosen experts (the paper's cached inference), in PyTorch.

    x [T, D], w_in [E, 2H, D], b_in [E, 2H], w_out [E, D, H], ids [k] int64, weights [k]
    -> [T, D] = sum_j weights[j] * expert_{ids[j]}(x). The k experts' input projections run as
    one concatenated GEMM and their down-projections as one GEMM over the concatenated hidden.
    """
    H = w_out.shape[-1]
    k = ids.shape[0]
    w = w_in[ids]                                            # [k, 2H, D]
    h = torch.baddbmm(b_in[ids].unsqueeze(1), x.expand(k, *x.shape), w.transpose(1, 2))
    value, gate = h[..., :H], h[..., H:]                     # [k, T, H] each
    a = value * F.silu(gate) * weights.view(k, 1, 1).to(h.dtype)
    # [T, k*H] @ [k*H, D]: one down-projection accumulating every chosen expert.
    a = a.transpose(0, 1).reshape(x.shape[0], k * H)
    return a @ w_out[ids].transpose(1, 2).reshape(k * H, -1)


class SwiGLUExperts(nn.Module):
    """E SwiGLU experts D -> hidden -> D, weights stacked as [E, ...] parameters."""

    def __init__(self, n_experts: int, dim: int, hidden: int, dropout: float):
        super().__init__()
        self.n_experts, self.dim, self.hidden = n_experts, dim, hidden
        self.w_in = nn.Parameter(torch.empty(n_experts, 2 * hidden, dim))
        self.b_in = nn.Parameter(torch.zeros(n_experts, 2 * hidden))
        self.w_out = nn.Parameter(torch.empty(n_experts, dim, hidden))
        self.dropout = nn.Dropout(dropout)
        nn.init.normal_(self.w_in, std=0.02)
        nn.init.normal_(self.w_out, std=0.02)

    @property
    def params_per_expert(self) -> int:
        return 3 * self.dim * self.hidden + 2 * self.hidden

    def expert(self, e: int, x: Tensor) -> Tensor:
        """Expert e on x [N, D] -> [N, D]."""
        value, gate = F.linear(x, self.w_in[e], self.b_in[e]).chunk(2, dim=-1)
        return F.linear(self.dropout(value * F.silu(gate)), self.w_out[e])

    def forward(self, x: Tensor, ids: Tensor, weights: Tensor) -> Tensor:
        """Loop over experts: x [N, D], ids [N, k], weights [N, k] -> sum_j weights * expert(x).

        Gradients reach the router through `weights`.
        """
        out = torch.zeros_like(x)
        for e in range(self.n_experts):
            token, slot = (ids == e).nonzero(as_tuple=True)
            if token.numel() == 0:
                continue
            y = self.expert(e, x[token]) * weights[token, slot].unsqueeze(-1).to(x.dtype)
            out.index_add_(0, token, y)
        return out
