"""DP-T baseline: Diffusion Policy's transformer (Chi et al. 2023) as an EDM denoiser.

Action tokens (a linear embedding of the noisy chunk plus learned positions) run through pre-norm
transformer decoder layers: causal self-attention among the action tokens, then cross-attention
to a conditioning sequence [noise token, goal token, observation tokens] (each a linear map plus a
learned position, passed through a small MLP encoder as in Chi's n_cond_layers=0 setting). The
noise enters only through that cross-attended token, not through every attention as in MoDE.
Causal: action step t depends on steps <= t of the noisy chunk (Chi's causal_attn=True) and on
the whole conditioning sequence.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

from ..utils.validation import check_finite_numbers, check_ints
from .embeddings import NoiseEmbedding
from .denoiser import DenoiserOutput, TokenLayout, check_denoiser_inputs


@dataclass
class DPTConfig(TokenLayout):
    architecture: str = "dp-t"
    embed_dim: int = 1024
    n_layers: int = 8
    n_heads: int = 16
    dropout: float = 0.1
    """Inside the decoder layers (attention and feed-forward)."""
    emb_dropout: float = 0.0
    causal: bool = True
    lb_weight: float = 0.0

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.architecture != "dp-t":
            raise ValueError(f"DPTConfig.architecture={self.architecture!r}: must be 'dp-t'")
        check_ints(self, ("embed_dim", "n_layers", "n_heads"))
        check_finite_numbers(self, ("dropout", "emb_dropout", "lb_weight"))
        if self.embed_dim % self.n_heads:
            raise ValueError(f"DPTConfig.embed_dim={self.embed_dim} is not divisible by "
                             f"n_heads={self.n_heads}")
        for name in ("dropout", "emb_dropout"):
            if not 0.0 <= getattr(self, name) < 1.0:
                raise ValueError(f"DPTConfig.{name}={getattr(self, name)!r}: must be in [0, 1)")
        if self.lb_weight != 0.0:
            raise ValueError("DPTConfig.lb_weight: DP-T has no experts; must be 0")

    @property
    def n_cond_tokens(self) -> int:
        return 2 + self.n_obs_tokens



class DPTransformer(nn.Module):
    """Cross-attention diffusion transformer: forward(x, c_noise, cond) like mode.MoDE."""

    def __init__(self, cfg: DPTConfig):
        super().__init__()
        self.cfg = cfg
        D = cfg.embed_dim
        self.action_proj = nn.Linear(cfg.action_dim, D)
        self.pos_emb = nn.Parameter(torch.zeros(1, cfg.action_horizon, D))
        self.noise_emb = NoiseEmbedding(D)
        self.goal_proj = nn.Linear(cfg.goal_dim, D)
        self.obs_proj = nn.Linear(cfg.obs_dim, D) if cfg.n_obs_tokens else None
        self.cond_pos_emb = nn.Parameter(torch.zeros(1, cfg.n_cond_tokens, D))
        self.cond_encoder = nn.Sequential(nn.Linear(D, 4 * D), nn.Mish(), nn.Linear(4 * D, D))
        self.drop = nn.Dropout(cfg.emb_dropout)
        layer = nn.TransformerDecoderLayer(D, cfg.n_heads, 4 * D, cfg.dropout, activation="gelu",
                                           batch_first=True, norm_first=True)
        self.decoder = nn.TransformerDecoder(layer, cfg.n_layers)
        self.ln_f = nn.LayerNorm(D)
        self.head = nn.Linear(D, cfg.action_dim)
        mask = torch.full((cfg.action_horizon, cfg.action_horizon), float("-inf")).triu(1)
        self.register_buffer("causal_mask", mask if cfg.causal else None, persistent=False)
        nn.init.normal_(self.pos_emb, std=0.02)
        nn.init.normal_(self.cond_pos_emb, std=0.02)

    def forward(self, x: Tensor, c_noise: Tensor, cond: dict[str, Tensor],
                generator: torch.Generator | None = None) -> DenoiserOutput:
        """x [B, chunk, A], c_noise [B], cond {"goal", "obs"} -> DenoiserOutput(out [B, chunk, A])."""
        check_denoiser_inputs(self.cfg, x, c_noise, cond)
        parts = [self.noise_emb(c_noise).unsqueeze(1), self.goal_proj(cond["goal"]).unsqueeze(1)]
        if self.obs_proj is not None:
            parts.append(self.obs_proj(cond["obs"]))
        memory = self.cond_encoder(self.drop(torch.cat(parts, dim=1) + self.cond_pos_emb))
        h = self.drop(self.action_proj(x) + self.pos_emb)                 # [B, chunk, D]
        mask = self.causal_mask.to(h.dtype) if self.causal_mask is not None else None
        h = self.decoder(h, memory, tgt_mask=mask)
        return DenoiserOutput(self.head(self.ln_f(h)), x.new_zeros(()), [])
