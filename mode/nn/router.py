"""Router: which experts each token uses, and the load-balancing loss.

Under noise routing (MoDE) the router's input is the noise embedding alone, so the decision is a
function of sigma and can be precomputed for a sampling schedule (expert caching).
"""

from __future__ import annotations

from typing import Callable, NamedTuple

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ..utils.draws import BatchDraws, as_draws


class Routing(NamedTuple):
    """One MoE layer's routing decision for a batch."""

    ids: Tensor      # [B, T, k] int64 expert ids, no repeats within a token
    weights: Tensor  # [B, T, k] selected probabilities renormalised to sum to 1
    probs: Tensor    # [B, T, E] full router softmax


ROUTER_NETS = ("mlp", "linear")


class Router(nn.Module):
    """Router probabilities softmax(net(x)); weights truncated-normal(init_std), zero biases.

    net "mlp" (default): Linear(D, 2D) -> GELU -> Linear(2D, E), as in the authors' code.
    net "linear": one Linear(D, E), the paper's formula softmax(phi W_R) (plus a bias).
    """

    def __init__(self, dim: int, n_experts: int, init_std: float, net: str = "mlp"):
        super().__init__()
        if net not in ROUTER_NETS:
            raise ValueError(f"Router: net={net!r} must be one of {ROUTER_NETS}")
        if net == "mlp":
            self.net = nn.Sequential(nn.Linear(dim, 2 * dim), nn.GELU(),
                                     nn.Linear(2 * dim, n_experts))
        else:
            self.net = nn.Sequential(nn.Linear(dim, n_experts))
        for layer in self.net:
            if not isinstance(layer, nn.Linear):
                continue
            nn.init.trunc_normal_(layer.weight, std=init_std, a=-2 * init_std, b=2 * init_std)
            nn.init.zeros_(layer.bias)

    def forward(self, x: Tensor) -> Tensor:
        """x [..., D] -> probabilities [..., E]."""
        logits = self.net(x).float()
        # softmax subtracts the max internally, so large logits cannot overflow.
        return F.softmax(logits, dim=-1)


def select_experts(probs: Tensor, k: int, sample: bool,
                   generator: "torch.Generator | BatchDraws | None" = None
                   ) -> tuple[Tensor, Tensor]:
    """probs [B, ..., E] -> (ids [B, ..., k], renormalised weights [B, ..., k]).

    sample=True: k draws without replacement from probs (training), by the Gumbel-top-k trick:
    the top k of log p + Gumbel noise are distributed exactly as k sequential draws without
    replacement, and the uniforms are drawn per sample (mode.utils.draws), so data-parallel shards draw
    what one process would. sample=False: deterministic top-k. The weights are gathered from
    probs, so gradients reach the router through them, except at k = 1, where the renormalised
    weight is exactly 1: a top-1 (or shared + top-1) router learns through the balance loss only.
    """
    flat = probs.reshape(-1, probs.shape[-1])
    if sample:
        u = as_draws(generator, probs.shape[0]).rand(*probs.shape, dtype=torch.float32)
        u = u.to(flat.device).reshape(flat.shape).clamp(1e-12, 1 - 1e-7)
        keys = flat.detach().clamp_min(1e-30).log() - (-u.log()).log()
        ids = keys.topk(k, dim=-1).indices
    else:
        ids = flat.topk(k, dim=-1).indices
    weights = flat.gather(-1, ids)
    weights = weights / weights.sum(dim=-1, keepdim=True)
    shape = (*probs.shape[:-1], k)
    return ids.reshape(shape), weights.reshape(shape)


def load_balancing_loss(routing: Routing, mode: str = "softmax",
                        reduce_fraction: "Callable[[Tensor], Tensor] | None" = None) -> Tensor:
    """Switch-Transformer balance loss LB = E * sum_i f_i P_i over all tokens of the batch.

    f_i: fraction of tokens whose selected experts include i (as in the paper's formula, so it sums
    to k and LB = k at perfectly uniform routing); P_i: the mean full-softmax probability of
    expert i (mode="softmax", the paper and the literature) or the mean renormalised selected weight
    (mode="topk", the authors' code). Only P_i carries gradient. `reduce_fraction` averages f
    over data-parallel shards (equal shard sizes), so each shard's E sum f_i P_i has the
    gradient share of the global loss.
    """
    E = routing.probs.shape[-1]
    ids = routing.ids.reshape(-1, routing.ids.shape[-1])
    hits = torch.zeros(ids.shape[0], E, device=ids.device).scatter_(1, ids, 1.0)
    f = hits.mean(dim=0)
    if reduce_fraction is not None:
        f = reduce_fraction(f)
    if mode == "softmax":
        p = routing.probs.reshape(-1, E).mean(dim=0)
    elif mode == "topk":
        w = routing.weights.reshape(-1, routing.weights.shape[-1])
        p = torch.zeros(ids.shape[0], E, device=w.device, dtype=w.dtype).scatter(1, ids, w)
        p = p.mean(dim=0)
    else:
        raise ValueError(f"load_balancing_loss: unknown mode {mode!r}")
    return E * (f * p).sum()
