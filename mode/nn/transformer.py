"""The MoDE denoising transformer F(c_in x, c_noise, context) and its parameter count."""

from __future__ import annotations

from typing import Callable

import torch
from torch import Tensor, nn

from .attention import CausalSelfAttention
from .config import MoDEConfig
from .denoiser import DenoiserOutput, check_denoiser_inputs
from .embeddings import NoiseEmbedding
from .moe import MoELayer
from .norm import RMSNorm
from .router import Routing


class Block(nn.Module):
    """h = x + Attn(RMSNorm(x) + e); out = h + MoE(RMSNorm(h), e).

    The noise embedding e is added to the normalised attention input of every token in every
    block (noise-conditioned self-attention): RMSNorm(x) W + e W keeps the per-step term foldable
    into a bias for cached inference. With noise_conditioning="film", FiLM scale/shift from e
    (zero-initialised, identity at start) modulate both normalised inputs instead.
    """

    def __init__(self, cfg: MoDEConfig):
        super().__init__()
        self.cfg = cfg
        D = cfg.embed_dim
        self.attn_norm = RMSNorm(D, cfg.norm_eps)
        self.attn = CausalSelfAttention(D, cfg.n_heads, cfg.attn_dropout, cfg.norm_eps)
        self.mlp_norm = RMSNorm(D, cfg.norm_eps)
        self.moe = MoELayer(cfg)
        self.drop = nn.Dropout(cfg.resid_dropout)
        self.film = nn.Linear(D, 4 * D) if cfg.noise_conditioning == "film" else None
        if self.film is not None:
            nn.init.zeros_(self.film.weight)
            nn.init.zeros_(self.film.bias)

    def forward(self, x: Tensor, e: Tensor, generator: torch.Generator | None = None
                ) -> tuple[Tensor, Tensor, Routing | None]:
        """x [B, T, D], e [B, D] -> (x' [B, T, D], lb loss, routing)."""
        cond = e.unsqueeze(1)                                       # [B, 1, D]
        h = self.attn_norm(x)
        if self.film is not None:
            g1, b1, g2, b2 = self.film(cond).chunk(4, dim=-1)
            h = h * (1 + g1) + b1
        if self.cfg.noise_in_attention:
            h = h + cond
        x = x + self.drop(self.attn(h))
        m = self.mlp_norm(x)
        if self.film is not None:
            m = m * (1 + g2) + b2
        y, lb, routing = self.moe(m, e, generator)
        base = x if self.cfg.block_style == "prenorm" else m
        return base + self.drop(y), lb, routing


class MoDE(nn.Module):
    """Mixture-of-Denoising-Experts transformer.

    Tokens: [noise e][goal][obs_1..obs_n][action_1..action_chunk], causal attention. The goal,
    observation and action projections are bias-free linear maps; positions are learned and
    zero-initialised, one per token (DECIDE: the authors give both image tokens and the first
    action one shared position; we give every token its own), and the noise token has none.
    Output: final RMSNorm, then Linear(D, action_dim) on the action tokens.

    Training-time routing draws experts from the router softmax (see MoDEConfig.router_sampling);
    eval-time routing is the deterministic top-k. The caller owns EDM preconditioning
    (see mode.EDM): `x` is the c_in-scaled noisy action chunk and `c_noise` = ln(sigma) / 4.
    """

    def __init__(self, cfg: MoDEConfig):
        super().__init__()
        if not isinstance(cfg, MoDEConfig):
            raise TypeError(f"MoDE expects a MoDEConfig, got {type(cfg).__name__}")
        self.cfg = cfg
        D = cfg.embed_dim
        self.noise_emb = NoiseEmbedding(D, cfg.noise_embedding)
        self.goal_proj = nn.Linear(cfg.goal_dim, D, bias=False)
        self.obs_proj = nn.Linear(cfg.obs_dim, D, bias=False) if cfg.n_obs_tokens else None
        self.action_proj = nn.Linear(cfg.action_dim, D, bias=False)
        self.pos_emb = nn.Parameter(torch.zeros(1, cfg.n_tokens - int(cfg.has_noise_token), D))
        # Real-time chunking trained with prefixes: added to the action tokens of the clean prefix.
        self.prefix_emb = nn.Parameter(torch.randn(D) * 0.02) if cfg.rtc_prefix_steps else None
        self.drop = nn.Dropout(cfg.resid_dropout)
        self.blocks = nn.ModuleList(Block(cfg) for _ in range(cfg.n_layers))
        self.norm = RMSNorm(D, cfg.norm_eps)
        self.head = nn.Linear(D, cfg.action_dim)
        for lin in (self.goal_proj, self.obs_proj, self.action_proj, self.head):
            if lin is not None:
                nn.init.normal_(lin.weight, std=0.02)
        nn.init.zeros_(self.head.bias)

    def freeze_routers(self) -> None:
        """Fine-tuning as in the paper: routers frozen and deterministic (top-k in training
        too), load-balancing loss off (lb_weight 0)."""
        for block in self.blocks:
            if block.moe.router is not None:
                block.moe.router.requires_grad_(False)
            block.moe.sample_routing = False
        self.cfg.lb_weight = 0.0

    def set_fraction_reducer(self, reduce: Callable[[Tensor], Tensor] | None) -> None:
        """Data-parallel training: `reduce` averages each layer's load-balancing fractions f_i
        over the shards (None: this process's batch alone)."""
        for block in self.blocks:
            block.moe.reduce_fraction = reduce

    def check_inputs(self, x: Tensor, c_noise: Tensor, cond: dict[str, Tensor]) -> None:
        """Raise ValueError naming the offending input (shape, dtype, unknown key)."""
        check_denoiser_inputs(self.cfg, x, c_noise, cond)

    def embed_tokens(self, x: Tensor, cond: dict[str, Tensor]) -> Tensor:
        """Content tokens with positions, without the noise token: [B, T - has_noise, D]."""
        parts = [self.goal_proj(cond["goal"]).unsqueeze(1)]
        if self.obs_proj is not None:
            parts.append(self.obs_proj(cond["obs"]))
        actions = self.action_proj(x)                              # [B, chunk, D]
        if "prefix" in cond:                                       # [B, chunk] 1 = clean prefix
            actions = actions + cond["prefix"].to(actions).unsqueeze(-1) * self.prefix_emb
        parts.append(actions)
        return torch.cat(parts, dim=1) + self.pos_emb

    def forward(self, x: Tensor, c_noise: Tensor, cond: dict[str, Tensor],
                generator: torch.Generator | None = None) -> DenoiserOutput:
        """x [B, chunk, action_dim], c_noise [B], cond {"goal": [B, goal_dim],
        "obs": [B, n_obs_tokens, obs_dim], optionally "prefix": [B, chunk] (see
        MoDEConfig.rtc_prefix_steps)} -> DenoiserOutput(out [B, chunk, action_dim], ...).

        `generator` seeds the training-time expert draws.
        """
        self.check_inputs(x, c_noise, cond)
        e = self.noise_emb(c_noise)                                 # [B, D]
        tokens = self.embed_tokens(x, cond)
        if self.cfg.has_noise_token:
            tokens = torch.cat([e.unsqueeze(1), tokens], dim=1)
        h = self.drop(tokens)
        lb_total = h.new_zeros(())
        routing = []
        for block in self.blocks:
            h, lb, r = block(h, e, generator)
            lb_total = lb_total + lb
            routing.append(r)
        h = self.norm(h[:, -self.cfg.action_horizon:])
        return DenoiserOutput(self.head(h), lb_total / len(self.blocks), routing)


def count_parameters(model: nn.Module) -> dict[str, int]:
    """{"total": all parameters, "active": parameters one inference forward uses}.

    active = total minus the routed experts a token does not use (E_routed - k_routed per MoE
    layer) and, under noise routing, minus the routers: their decisions depend on sigma alone and
    are precomputed for the sampling schedule (the paper's expert caching), so inference never runs
    them. Under token routing the routers run every forward and count as active. For the "paper"
    preset this gives ~453M total and ~235M active (MODE_FACTS section 7).
    """
    total = sum(p.numel() for p in model.parameters())
    inactive = 0
    for module in model.modules():
        if isinstance(module, MoELayer):
            cfg = module.cfg
            unused = cfg.n_routed_experts - cfg.routed_top_k
            inactive += unused * module.experts.params_per_expert
            if module.router is not None and cfg.routing == "noise":
                inactive += sum(p.numel() for p in module.router.parameters())
    return {"total": total, "active": total - inactive}
