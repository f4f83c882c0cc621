"""DP-CNN baseline: Diffusion Policy's conditional 1-D temporal U-Net (Chi et al. 2023) as an EDM
denoiser, with the same preconditioning, sampler, chunking and noise embedding as MoDE.

Residual blocks of [Conv1d -> GroupNorm -> Mish] x 2 over the action chunk, FiLM-conditioned
(scale and shift) after the first conv on a global condition = [noise embedding, goal, obs tokens
flattened]. The U-Net halves the time axis at each level but the last and mirrors it back with
skip connections. Chi's U-Net needs the chunk length divisible by 2^(levels - 1); a chunk of 10
is padded at the end (repeating the last step) to the next multiple and the output cropped.
Non-causal: every output step sees the whole chunk (convolutions look both ways).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ..utils.validation import check_ints
from .embeddings import NoiseEmbedding
from .denoiser import DenoiserOutput, TokenLayout, check_denoiser_inputs


@dataclass
class DPCNNConfig(TokenLayout):
    architecture: str = "dp-cnn"
    down_dims: list[int] = field(default_factory=lambda: [256, 512, 1024])
    """Channels per U-Net level (Chi et al.: 256, 512, 1024)."""
    kernel_size: int = 5
    n_groups: int = 8
    noise_embed_dim: int = 256
    lb_weight: float = 0.0
    """No experts, no load balancing (kept so EDM.loss reads every denoiser alike)."""

    def __post_init__(self) -> None:
        super().__post_init__()
        self.down_dims = list(self.down_dims)
        if self.architecture != "dp-cnn":
            raise ValueError(f"DPCNNConfig.architecture={self.architecture!r}: must be 'dp-cnn'")
        check_ints(self, ("kernel_size", "n_groups", "noise_embed_dim"))
        if not self.down_dims or any(not isinstance(d, int) or d < 1 or d % self.n_groups
                                     for d in self.down_dims):
            raise ValueError(f"DPCNNConfig.down_dims={self.down_dims}: positive integers "
                             f"divisible by n_groups={self.n_groups}")
        if self.kernel_size % 2 == 0:
            raise ValueError(f"DPCNNConfig.kernel_size={self.kernel_size}: must be odd")
        if self.lb_weight != 0.0:
            raise ValueError("DPCNNConfig.lb_weight: DP-CNN has no experts; must be 0")

    @property
    def cond_dim(self) -> int:
        return self.noise_embed_dim + self.goal_dim + self.n_obs_tokens * self.obs_dim

    @property
    def padded_horizon(self) -> int:
        step = 2 ** (len(self.down_dims) - 1)
        return math.ceil(self.action_horizon / step) * step



class Conv1dBlock(nn.Sequential):
    def __init__(self, cin: int, cout: int, k: int, groups: int):
        super().__init__(nn.Conv1d(cin, cout, k, padding=k // 2), nn.GroupNorm(groups, cout),
                         nn.Mish())


class ConditionalResBlock1D(nn.Module):
    """x [B, cin, T], cond [B, cond_dim] -> [B, cout, T]; FiLM after the first conv."""

    def __init__(self, cin: int, cout: int, cond_dim: int, k: int, groups: int):
        super().__init__()
        self.block1 = Conv1dBlock(cin, cout, k, groups)
        self.block2 = Conv1dBlock(cout, cout, k, groups)
        self.film = nn.Sequential(nn.Mish(), nn.Linear(cond_dim, 2 * cout))
        self.residual = nn.Conv1d(cin, cout, 1) if cin != cout else nn.Identity()

    def forward(self, x: Tensor, cond: Tensor) -> Tensor:
        h = self.block1(x)
        scale, shift = self.film(cond).unsqueeze(-1).chunk(2, dim=1)
        h = self.block2(scale * h + shift)
        return h + self.residual(x)


class DPCNN(nn.Module):
    """The conditional U-Net denoiser: forward(x, c_noise, cond) like mode.MoDE."""

    def __init__(self, cfg: DPCNNConfig):
        super().__init__()
        self.cfg = cfg
        k, g, C = cfg.kernel_size, cfg.n_groups, cfg.cond_dim
        self.noise_emb = NoiseEmbedding(cfg.noise_embed_dim)
        self.noise_mlp = nn.Sequential(nn.Linear(cfg.noise_embed_dim, 4 * cfg.noise_embed_dim),
                                       nn.Mish(),
                                       nn.Linear(4 * cfg.noise_embed_dim, cfg.noise_embed_dim))
        dims = [cfg.action_dim, *cfg.down_dims]
        levels = list(zip(dims[:-1], dims[1:]))
        self.down = nn.ModuleList()
        for i, (cin, cout) in enumerate(levels):
            last = i == len(levels) - 1
            self.down.append(nn.ModuleList([
                ConditionalResBlock1D(cin, cout, C, k, g), ConditionalResBlock1D(cout, cout, C, k, g),
                nn.Conv1d(cout, cout, 3, stride=2, padding=1) if not last else nn.Identity()]))
        mid = cfg.down_dims[-1]
        self.mid = nn.ModuleList([ConditionalResBlock1D(mid, mid, C, k, g),
                                  ConditionalResBlock1D(mid, mid, C, k, g)])
        self.up = nn.ModuleList()
        for cin, cout in reversed(levels[1:]):      # as Chi et al.: the top skip is unused
            self.up.append(nn.ModuleList([
                ConditionalResBlock1D(2 * cout, cin, C, k, g), ConditionalResBlock1D(cin, cin, C, k, g),
                nn.ConvTranspose1d(cin, cin, 4, stride=2, padding=1)]))
        start = cfg.down_dims[0]
        self.final = nn.Sequential(Conv1dBlock(start, start, k, g), nn.Conv1d(start, cfg.action_dim, 1))

    def forward(self, x: Tensor, c_noise: Tensor, cond: dict[str, Tensor],
                generator: torch.Generator | None = None) -> DenoiserOutput:
        """x [B, chunk, A], c_noise [B], cond {"goal", "obs"} -> DenoiserOutput(out [B, chunk, A])."""
        check_denoiser_inputs(self.cfg, x, c_noise, cond)     # the same contract as MoDE
        cfg = self.cfg
        B, T, _ = x.shape
        parts = [self.noise_mlp(self.noise_emb(c_noise)), cond["goal"]]
        if cfg.n_obs_tokens:
            parts.append(cond["obs"].reshape(B, -1))
        g = torch.cat(parts, dim=-1)                                   # [B, cond_dim]
        h = x.transpose(1, 2)                                          # [B, A, T]
        if cfg.padded_horizon > T:
            h = F.pad(h, (0, cfg.padded_horizon - T), mode="replicate")
        skips = []
        for res1, res2, downsample in self.down:
            h = res2(res1(h, g), g)
            skips.append(h)
            h = downsample(h)
        for res in self.mid:
            h = res(h, g)
        for res1, res2, upsample in self.up:
            h = torch.cat([h, skips.pop()], dim=1)
            h = upsample(res2(res1(h, g), g))
        out = self.final(h)[..., :T].transpose(1, 2)                    # [B, chunk, A]
        return DenoiserOutput(out, x.new_zeros(()), [])
