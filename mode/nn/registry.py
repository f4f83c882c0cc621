"""The denoiser architectures a policy can use, by name: MoDE and the paper's two baselines.

Each follows the contract of nn/denoiser.py. Presets: "paper" (the paper's sizes) and "small"
(for a CPU) for each architecture.
"""

from __future__ import annotations

from typing import Any, Union

from torch import nn

from .config import MoDEConfig
from .dp_cnn import DPCNN, DPCNNConfig
from .dp_transformer import DPTConfig, DPTransformer
from .transformer import MoDE

ARCHITECTURES = ("mode", "dp-cnn", "dp-t")
DenoiserConfig = Union[MoDEConfig, DPCNNConfig, DPTConfig]

BASELINE_PRESETS: dict[str, dict[str, dict[str, Any]]] = {
    # Chi et al.'s image-task U-Net widths; the paper reports 321M for DP-CNN in CALVIN's setup
    # (ours: 296M in the same token layout, without encoders).
    "dp-cnn": {"paper": {"down_dims": [512, 1024, 2048], "kernel_size": 5},
               "small": {"down_dims": [64, 128, 256], "kernel_size": 5, "noise_embed_dim": 128}},
    # The paper's best DP-T: 8 layers at D = 1024 (194M active in CALVIN's setup; ours 145M
    # without encoders).
    "dp-t": {"paper": {"embed_dim": 1024, "n_layers": 8, "n_heads": 16},
             "small": {"embed_dim": 256, "n_layers": 4, "n_heads": 4}},
}


def architecture_of(cfg: Any) -> str:
    return getattr(cfg, "architecture", "mode")


def preset(architecture: str, name: str = "small", **overrides: Any) -> DenoiserConfig:
    if architecture == "mode":
        return MoDEConfig.preset(name, **overrides)
    if architecture not in BASELINE_PRESETS:
        raise ValueError(f"unknown architecture {architecture!r}; use one of {ARCHITECTURES}")
    if name not in BASELINE_PRESETS[architecture]:
        raise ValueError(f"unknown {architecture} preset {name!r}; use one of "
                         f"{sorted(BASELINE_PRESETS[architecture])}")
    cls = DPCNNConfig if architecture == "dp-cnn" else DPTConfig
    return cls.from_dict({**BASELINE_PRESETS[architecture][name], **overrides})


def config_from_dict(d: dict[str, Any]) -> DenoiserConfig:
    arch = d.get("architecture", "mode")
    if arch == "mode":
        return MoDEConfig.from_dict(d)
    if arch == "dp-cnn":
        return DPCNNConfig.from_dict(d)
    if arch == "dp-t":
        return DPTConfig.from_dict(d)
    raise ValueError(f"unknown architecture {arch!r}; use one of {ARCHITECTURES}")


def build_denoiser(cfg: DenoiserConfig) -> nn.Module:
    if isinstance(cfg, MoDEConfig):
        return MoDE(cfg)
    if isinstance(cfg, DPCNNConfig):
        return DPCNN(cfg)
    if isinstance(cfg, DPTConfig):
        return DPTransformer(cfg)
    raise TypeError(f"not a denoiser config: {type(cfg).__name__}")
