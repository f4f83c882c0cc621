"""TrainConfig: the optimisation recipe of a run (AdamW, schedule, EMA, checkpoints), validated."""

from __future__ import annotations

from dataclasses import dataclass

from ..utils.validation import check_finite_numbers, check_ints


@dataclass
class TrainConfig:
    steps: int = 2000
    batch_size: int = 64
    lr: float = 1e-4
    beta1: float = 0.9
    beta2: float = 0.95
    weight_decay: float = 0.05
    """Applied to matrices and conv kernels only; biases, norm gains, positional and task
    embeddings are exempt (decaying them only shrinks offsets and scales)."""
    warmup_frac: float = 0.02
    """Linear warm-up from 0.1x lr over this fraction of the steps, then hold_frac at lr, then
    cosine to 0 (MODE_FACTS section 6)."""
    hold_frac: float = 0.08
    ema: bool = True
    ema_max: float = 0.9999
    grad_accum: int = 1
    bf16: bool = False
    """bf16 autocast for the forward pass (weights and optimizer stay fp32)."""
    seed: int = 0
    ckpt_every: int = 500
    log_every: int = 50
    num_workers: int = 0
    val_every: int = 0
    """Every this many steps (0 = never): action MSE of sampled chunks on the validation set,
    with the EMA weights, and the rollout hook."""
    val_windows: int = 256
    freeze_routers: bool = False
    """Fine-tuning: routers frozen and deterministic, load-balancing loss off (the paper)."""
    progress: bool = True
    tensorboard: bool = False
    """Write loss, lr and validation figures to <out>/tensorboard (needs `pip install
    tensorboard`; refused with that hint when it is missing)."""

    def __post_init__(self) -> None:
        check_ints(self, ("steps", "batch_size", "grad_accum", "ckpt_every", "log_every"))
        check_ints(self, ("seed", "num_workers", "val_every", "val_windows"), minimum=0)
        check_finite_numbers(self, ("lr", "beta1", "beta2", "weight_decay", "warmup_frac",
                                    "hold_frac", "ema_max"))
        if not self.lr > 0:
            raise ValueError(f"TrainConfig.lr={self.lr!r}: must be > 0")
        if self.weight_decay < 0:
            raise ValueError(f"TrainConfig.weight_decay={self.weight_decay!r}: must be >= 0")
        for name in ("beta1", "beta2", "ema_max"):
            if not 0 <= getattr(self, name) < 1:
                raise ValueError(f"TrainConfig.{name}={getattr(self, name)!r}: must be in [0, 1)")
        if min(self.warmup_frac, self.hold_frac) < 0 or self.warmup_frac + self.hold_frac > 1:
            raise ValueError("TrainConfig.warmup_frac and hold_frac must be >= 0 with a sum "
                             f"<= 1, got {self.warmup_frac} and {self.hold_frac}")
