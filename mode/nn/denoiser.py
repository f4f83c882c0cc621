"""The contract every denoiser shares (MoDE, DP-T, DP-CNN): token layout, output, input checks.

Every denoiser takes forward(x [B, chunk, A], c_noise [B], cond {"goal", "obs"}) and returns a
DenoiserOutput, so EDM, the sampler, the policy and the trainer treat them alike.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, NamedTuple

from torch import Tensor

from ..utils.validation import DictConfig, check_finite_numbers, check_ints
from .router import Routing


class DenoiserOutput(NamedTuple):
    out: Tensor                    # [B, chunk, action_dim] raw network output F
    lb_loss: Tensor                # scalar: load-balancing loss averaged over layers
    routing: list[Routing | None]  # one entry per block (None where a layer has no router)


def check_denoiser_inputs(cfg: Any, x: Tensor, c_noise: Tensor, cond: dict[str, Tensor]) -> None:
    """The input contract every denoiser shares; raises ValueError naming the offending input
    (shape, dtype, unknown key). `cfg` has action_horizon, action_dim, goal_dim, n_obs_tokens,
    obs_dim. cond may carry "prefix" [B, chunk] (1 = a clean prefix action, 0 = noisy) for a
    denoiser trained with real-time chunking prefixes (cfg.rtc_prefix_steps > 0)."""
    if not isinstance(x, Tensor) or x.dim() != 3 or x.shape[1:] != (cfg.action_horizon,
                                                                     cfg.action_dim):
        raise ValueError(f"x: expected [B, {cfg.action_horizon}, {cfg.action_dim}], got "
                         f"{tuple(x.shape) if isinstance(x, Tensor) else type(x).__name__}")
    if not x.is_floating_point():
        raise ValueError(f"x: expected a floating dtype, got {x.dtype}")
    B = x.shape[0]
    if not isinstance(c_noise, Tensor) or c_noise.shape != (B,):
        raise ValueError(f"c_noise: expected shape [{B}], got "
                         f"{tuple(c_noise.shape) if isinstance(c_noise, Tensor) else c_noise}")
    if not isinstance(cond, dict):
        raise ValueError(f"cond: expected a dict of tensors, got {type(cond).__name__}")
    expected = {"goal": (B, cfg.goal_dim)}
    if cfg.n_obs_tokens:
        expected["obs"] = (B, cfg.n_obs_tokens, cfg.obs_dim)
    optional = {"prefix": (B, cfg.action_horizon)} if getattr(cfg, "rtc_prefix_steps", 0) else {}
    if "prefix" in cond and not optional:
        raise ValueError("cond['prefix']: this denoiser was not trained with real-time chunking "
                         "prefixes (MoDEConfig.rtc_prefix_steps = 0); use inpainting instead")
    unknown = sorted(set(cond) - set(expected) - set(optional))
    missing = sorted(set(expected) - set(cond))
    if unknown or missing:
        raise ValueError(f"cond: missing keys {missing}, unknown keys {unknown}; "
                         f"expected {sorted(expected)}")
    for key, shape in {**expected, **{k: v for k, v in optional.items() if k in cond}}.items():
        t = cond[key]
        if not isinstance(t, Tensor) or tuple(t.shape) != shape:
            raise ValueError(f"cond[{key!r}]: expected shape {list(shape)}, got "
                             f"{tuple(t.shape) if isinstance(t, Tensor) else type(t).__name__}")
        if not t.is_floating_point():
            raise ValueError(f"cond[{key!r}]: expected a floating dtype, got {t.dtype}")


@dataclass
class TokenLayout(DictConfig):
    """What every denoiser (MoDE, DP-T, DP-CNN) reads and predicts: the action chunk and the
    conditioning tokens. PolicyConfig.create derives these fields from the observation spec."""

    action_dim: int = 7
    action_horizon: int = 10
    """Chunk length: number of action tokens predicted per sampling."""
    goal_dim: int = 512
    obs_dim: int = 512
    n_obs_tokens: int = 2
    sigma_data: float = 0.5
    """EDM's data standard deviation; stored with the model because sampling must use the value
    the model was trained with."""

    def __post_init__(self) -> None:
        check_ints(self, ("action_dim", "action_horizon", "goal_dim", "obs_dim"))
        check_ints(self, ("n_obs_tokens",), minimum=0)
        check_finite_numbers(self, ("sigma_data",))
        if self.sigma_data <= 0:
            raise ValueError(f"{type(self).__name__}.sigma_data={self.sigma_data!r}: must be > 0")
