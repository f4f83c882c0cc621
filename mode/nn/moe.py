"""MoE layer: a router picks experts (from the noise embedding or the token) and mixes them."""

from __future__ import annotations

from typing import Callable

import torch
from torch import Tensor, nn

from .config import MoDEConfig
from .experts import SwiGLUExperts
from .router import Router, Routing, load_balancing_loss, select_experts


class MoELayer(nn.Module):
    """Routed SwiGLU experts, plus an always-on shared expert when configured.

    With one routed expert (dense, or shared + one) there is no router and every token uses it.
    """

    def __init__(self, cfg: MoDEConfig):
        super().__init__()
        self.cfg = cfg
        D, H = cfg.embed_dim, cfg.expert_hidden
        self.experts = SwiGLUExperts(cfg.n_routed_experts, D, H, cfg.mlp_dropout)
        self.shared = SwiGLUExperts(1, D, H, cfg.mlp_dropout) if cfg.shared_expert else None
        self.router = (Router(D, cfg.n_routed_experts, cfg.router_init_std, cfg.router)
                       if cfg.has_router else None)
        # False when fine-tuning with frozen routers: training then routes like evaluation.
        self.sample_routing = True
        # Set by data-parallel training (MoDE.set_fraction_reducer): averages the
        # load-balancing fractions over shards.
        self.reduce_fraction: Callable[[Tensor], Tensor] | None = None

    def route(self, x: Tensor, noise_emb: Tensor,
              generator: torch.Generator | None = None) -> Routing | None:
        """x [B, T, D] (the MoE input), noise_emb [B, D] -> Routing with [B, T, ...] fields."""
        if self.router is None:
            return None
        cfg = self.cfg
        B, T, _ = x.shape
        sample = self.training and self.sample_routing and cfg.router_sampling != "topk"
        if cfg.routing == "token":
            probs = self.router(x)                                  # [B, T, E]
            ids, weights = select_experts(probs, cfg.routed_top_k, sample, generator)
            return Routing(ids, weights, probs)
        probs = self.router(noise_emb)                              # [B, E]: sigma only
        if sample and cfg.router_sampling == "token":
            probs = probs.unsqueeze(1).expand(B, T, -1)
            ids, weights = select_experts(probs, cfg.routed_top_k, sample, generator)
            return Routing(ids, weights, probs)
        ids, weights = select_experts(probs, cfg.routed_top_k, sample, generator)
        return Routing(ids.unsqueeze(1).expand(B, T, -1), weights.unsqueeze(1).expand(B, T, -1),
                       probs.unsqueeze(1).expand(B, T, -1))

    def forward(self, x: Tensor, noise_emb: Tensor, generator: torch.Generator | None = None
                ) -> tuple[Tensor, Tensor, Routing | None]:
        """x [B, T, D], noise_emb [B, D] -> (y [B, T, D], load-balancing loss, routing)."""
        B, T, D = x.shape
        flat = x.reshape(B * T, D)
        routing = self.route(x, noise_emb, generator)
        if routing is None:
            ids = torch.zeros(B * T, 1, dtype=torch.long, device=x.device)
            weights = torch.ones(B * T, 1, dtype=x.dtype, device=x.device)
            lb = x.new_zeros(())
        else:
            k = routing.ids.shape[-1]
            ids, weights = routing.ids.reshape(B * T, k), routing.weights.reshape(B * T, k)
            lb = load_balancing_loss(routing, self.cfg.lb_probs, self.reduce_fraction)
        y = self.experts(flat, ids, weights)
        if self.shared is not None:
            y = y + self.shared.expert(0, flat)
        return y.view(B, T, D), lb, routing
