"""Where a run trains: the device named by TrainConfig.device, checked before any work, and the
autocast that goes with it."""

from __future__ import annotations

import re
from contextlib import AbstractContextManager, nullcontext

import torch

DEVICE_PATTERN = re.compile(r"^(auto|cpu|mps|cuda(:\d+)?)$")


def check_device_name(name: str) -> None:
    """Syntax only (TrainConfig's validation); resolve_device checks that the device exists."""
    if not isinstance(name, str) or not DEVICE_PATTERN.match(name):
        raise ValueError(f"TrainConfig.device={name!r}: must be 'auto', 'cpu', 'cuda', "
                         "'cuda:N' or 'mps'")


def mps_available() -> bool:
    return bool(getattr(torch.backends, "mps", None) and torch.backends.mps.is_available())


def resolve_device(name: str, local_rank: int = 0) -> torch.device:
    """"auto": CUDA if available (this process's local rank under torchrun), else MPS, else
    the CPU. A device that is not there is a ValueError naming it."""
    check_device_name(name)
    if name == "auto":
        if torch.cuda.is_available():
            return torch.device("cuda", local_rank % torch.cuda.device_count())
        return torch.device("mps") if mps_available() else torch.device("cpu")
    device = torch.device(name)
    if device.type == "cuda":
        if not torch.cuda.is_available():
            raise ValueError(f"device={name!r}: CUDA is not available here (torch "
                             f"{torch.__version__}, built with CUDA {torch.version.cuda}); use "
                             "device='cpu' or 'auto'")
        index = local_rank if device.index is None else device.index
        if index >= torch.cuda.device_count():
            raise ValueError(f"device={name!r}: this machine has {torch.cuda.device_count()} "
                             f"CUDA device(s)")
        return torch.device("cuda", index)
    if device.type == "mps" and not mps_available():
        raise ValueError(f"device={name!r}: MPS (Apple GPU) is not available here")
    return device


def autocast(device: torch.device, bf16: bool, fp16: bool) -> AbstractContextManager:
    """bf16 (any device) or fp16 (CUDA, with a gradient scaler) autocast of the forward pass."""
    if fp16:
        return torch.autocast(device.type, dtype=torch.float16)
    if bf16:
        return torch.autocast(device.type, dtype=torch.bfloat16)
    return nullcontext()
