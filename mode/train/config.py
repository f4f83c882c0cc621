"""TrainConfig: the optimisation recipe of a run (AdamW, schedule, EMA, checkpoints), validated."""

from __future__ import annotations

from dataclasses import dataclass

from ..utils.validation import check_finite_numbers, check_ints
from .device import check_device_name


COMPILE_CHOICES = ("auto", "on", "off")
COMPILE_MIN_STEPS = 1000
"""compile="auto" compiles runs of at least this many steps: about 40 s of compilation is then
repaid (1.32x per step measured on the 2-core EPYC) and short runs (tests, probes) stay eager."""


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
    compile: str = "auto"
    """torch.compile the denoiser for training: "on", "off" or "auto" (on for CPU runs of at
    least COMPILE_MIN_STEPS steps where a C++ compiler is present, off otherwise). In place:
    parameter names, checkpoints and EMA are unchanged. It compiles once per run (the goal
    strings are looked up outside it; the expert draws are graph breaks) and costs about 40 s
    before the first step. Measured on the 2-core AVX2 EPYC, `mode demo`'s configuration: 0.41
    against 0.54 s per step (1.32x; bench/bench_train.py --compile both). Unmeasured on CUDA,
    so "auto" leaves it off there."""
    fp16: bool = False
    """fp16 autocast with a gradient scaler, for CUDA GPUs without bf16 (not with bf16)."""
    device: str = "auto"
    """"auto" (CUDA if available, else MPS, else the CPU), "cpu", "cuda", "cuda:N" or "mps".
    The policy, its EMA copy, statistics, encoders and batches live there; a device that is
    not present is an error before any work."""
    grad_clip: float = 0.0
    """Clip the global gradient norm to this (0 = off: the paper clips nothing). The norm
    before clipping is logged as grad_norm either way."""
    keep_last: int = 3
    """Checkpoints kept in <out>/checkpoints (the newest always; 0 keeps every one)."""
    seed: int = 0
    ckpt_every: int = 500
    log_every: int = 50
    num_workers: int = 0
    """DataLoader worker processes reading and collating batches ahead (0: in the main
    process). The data order and the results do not depend on it."""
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
        check_ints(self, ("seed", "num_workers", "val_every", "val_windows", "keep_last"),
                   minimum=0)
        check_finite_numbers(self, ("lr", "beta1", "beta2", "weight_decay", "warmup_frac",
                                    "hold_frac", "ema_max", "grad_clip"))
        check_device_name(self.device)
        if isinstance(self.compile, bool):           # JSON / Python booleans
            self.compile = "on" if self.compile else "off"
        if self.compile not in COMPILE_CHOICES:
            raise ValueError(f"TrainConfig.compile={self.compile!r}: must be one of "
                             f"{COMPILE_CHOICES}")
        if self.grad_clip < 0:
            raise ValueError(f"TrainConfig.grad_clip={self.grad_clip!r}: must be >= 0 (0 = off)")
        if self.bf16 and self.fp16:
            raise ValueError("TrainConfig: bf16 and fp16 autocast exclude each other")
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
