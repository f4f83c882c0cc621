"""Training: config, optimisation pieces, the trainer with exact resume, run setup, DDP."""

from .config import TrainConfig
from .device import resolve_device
from .loader import batches
from .optim import EMA, lr_factor, param_groups
from .setup import PreparedRun, prepare_run
from .trainer import Trainer, action_mse, clip_gradients, freeze_routers

__all__ = ["EMA", "PreparedRun", "TrainConfig", "Trainer", "action_mse", "batches",
           "clip_gradients", "freeze_routers", "lr_factor", "param_groups", "prepare_run",
           "resolve_device"]
