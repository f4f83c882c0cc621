"""Thin, checked wrappers around the native kernels of mode._C (one function per kernel).

The wrappers take torch tensors, check device and dtype, and pass zero-copy numpy views to C++.
The bindings re-check everything themselves, so a wrong call raises instead of crashing.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

try:
    from . import _C
except ImportError as err:  # a source checkout on sys.path shadows the installed package
    raise ImportError(
        f"mode._C is not built next to {__file__}: install the package with `pip install .` and "
        "run from outside the source folder (a source checkout does not contain the extension)"
    ) from err


def build_info() -> dict[str, str]:
    """Compiler, compiled ISA flags, detected CPU features, OpenMP version and threads."""
    return dict(_C.build_info())


def _cpu_view(t: Tensor, name: str, dtype: torch.dtype) -> np.ndarray:
    if not isinstance(t, Tensor):
        raise TypeError(f"{name}: expected a torch.Tensor, got {type(t).__name__}")
    if t.device.type != "cpu":
        raise ValueError(f"{name}: native kernels run on the CPU, got a tensor on {t.device}")
    if t.dtype != dtype:
        raise TypeError(f"{name}: expected dtype {dtype}, got {t.dtype}")
    return t.detach().numpy()


def swiglu_experts_ref(x: Tensor, w_in: Tensor, b_in: Tensor, w_out: Tensor, ids: Tensor,
                       weights: Tensor, num_threads: int | None = None) -> Tensor:
    """fp32 Eigen reference of the fused SwiGLU over chosen experts (see swiglu_reference).

    x [T, D] (any strides: copied if not contiguous); w_in [E, 2H, D], b_in [E, 2H],
    w_out [E, D, H] contiguous float32 (read in place); ids int64 [k]; weights float32 [k].
    Threads default to torch.get_num_threads(), so the kernel never oversubscribes torch's pool.
    """
    threads = torch.get_num_threads() if num_threads is None else int(num_threads)
    out = _C.swiglu_experts_ref(
        _cpu_view(x.contiguous() if isinstance(x, Tensor) else x, "x", torch.float32),
        _cpu_view(w_in, "w_in", torch.float32), _cpu_view(b_in, "b_in", torch.float32),
        _cpu_view(w_out, "w_out", torch.float32), _cpu_view(ids, "ids", torch.int64),
        _cpu_view(weights, "weights", torch.float32), threads)
    return torch.from_numpy(out)
