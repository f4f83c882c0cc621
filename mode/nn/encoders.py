"""Observation encoders: FiLM-conditioned ResNet-18/50 for images, DrQ random shift.

FiLM after each of the four stages: x <- (1 + gamma) x + beta with (gamma, beta) a linear map of
the goal embedding, zero-initialised, so at initialisation the network is the plain ResNet. No
pretrained weights are fetched: train from scratch, or load a local state dict yourself.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

DEPTHS = {18: ("basic", (2, 2, 2, 2)), 50: ("bottleneck", (3, 4, 6, 3))}


class BasicBlock(nn.Module):
    expansion = 1

    def __init__(self, cin: int, width: int, stride: int):
        super().__init__()
        cout = width * self.expansion
        self.conv1 = nn.Conv2d(cin, width, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(width)
        self.conv2 = nn.Conv2d(width, cout, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(cout)
        self.down = None if stride == 1 and cin == cout else nn.Sequential(
            nn.Conv2d(cin, cout, 1, stride, bias=False), nn.BatchNorm2d(cout))

    def forward(self, x: Tensor) -> Tensor:
        y = F.relu(self.bn1(self.conv1(x)))
        y = self.bn2(self.conv2(y))
        return F.relu(y + (x if self.down is None else self.down(x)))


class Bottleneck(nn.Module):
    expansion = 4

    def __init__(self, cin: int, width: int, stride: int):
        super().__init__()
        cout = width * self.expansion
        self.conv1 = nn.Conv2d(cin, width, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(width)
        self.conv2 = nn.Conv2d(width, width, 3, stride, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(width)
        self.conv3 = nn.Conv2d(width, cout, 1, bias=False)
        self.bn3 = nn.BatchNorm2d(cout)
        self.down = None if stride == 1 and cin == cout else nn.Sequential(
            nn.Conv2d(cin, cout, 1, stride, bias=False), nn.BatchNorm2d(cout))

    def forward(self, x: Tensor) -> Tensor:
        y = F.relu(self.bn1(self.conv1(x)))
        y = F.relu(self.bn2(self.conv2(y)))
        y = self.bn3(self.conv3(y))
        return F.relu(y + (x if self.down is None else self.down(x)))


class FiLMResNet(nn.Module):
    """ResNet-18 or -50 on [B, 3, H, W] images in [0, 1]; FiLM from a goal embedding [B, goal_dim]
    after every stage; global-average-pooled features [B, 512] (18) or [B, 2048] (50)."""

    MEAN = (0.485, 0.456, 0.406)
    STD = (0.229, 0.224, 0.225)

    def __init__(self, depth: int = 18, goal_dim: int = 512):
        super().__init__()
        if depth not in DEPTHS:
            raise ValueError(f"FiLMResNet depth={depth}: must be one of {sorted(DEPTHS)}")
        kind, layers = DEPTHS[depth]
        block = BasicBlock if kind == "basic" else Bottleneck
        self.stem = nn.Sequential(nn.Conv2d(3, 64, 7, 2, 3, bias=False), nn.BatchNorm2d(64),
                                  nn.ReLU(inplace=True), nn.MaxPool2d(3, 2, 1))
        stages, films, cin = [], [], 64
        for i, (width, n) in enumerate(zip((64, 128, 256, 512), layers)):
            blocks = []
            for j in range(n):
                blocks.append(block(cin, width, 2 if (j == 0 and i > 0) else 1))
                cin = width * block.expansion
            stages.append(nn.Sequential(*blocks))
            film = nn.Linear(goal_dim, 2 * cin)
            nn.init.zeros_(film.weight)
            nn.init.zeros_(film.bias)
            films.append(film)
        self.stages = nn.ModuleList(stages)
        self.films = nn.ModuleList(films)
        self.out_dim = cin
        self.register_buffer("mean", torch.tensor(self.MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(self.STD).view(1, 3, 1, 1), persistent=False)

    def forward(self, images: Tensor, goal: Tensor | None) -> Tensor:
        x = self.stem((images - self.mean) / self.std)
        for stage, film in zip(self.stages, self.films):
            x = stage(x)
            if goal is not None:
                gamma, beta = film(goal).unsqueeze(-1).unsqueeze(-1).chunk(2, dim=1)
                x = (1 + gamma) * x + beta
        return x.mean(dim=(2, 3))


def random_shift(images: Tensor, pad: int = 4, generator: torch.Generator | None = None) -> Tensor:
    """DrQ augmentation: replicate-pad by `pad` and crop back at a random offset per image."""
    B, C, H, W = images.shape
    padded = F.pad(images, (pad, pad, pad, pad), mode="replicate")
    dx = torch.randint(0, 2 * pad + 1, (B,), generator=generator)
    dy = torch.randint(0, 2 * pad + 1, (B,), generator=generator)
    rows = (dy.view(B, 1) + torch.arange(H).view(1, H)).to(images.device)   # [B, H]
    cols = (dx.view(B, 1) + torch.arange(W).view(1, W)).to(images.device)   # [B, W]
    out = padded[torch.arange(B).view(B, 1, 1), :, rows.view(B, H, 1), cols.view(B, 1, W)]
    return out.permute(0, 3, 1, 2)                                           # [B, C, H, W]
