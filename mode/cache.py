"""compile_cached: MoDE inference with the router removed and per-step constants folded.

For a fixed sampling schedule the route table gives every (step, layer) its experts and weights;
cached_denoiser.py applies the exact folds and runs the blocks. The compiled object follows the
model's weights: when any parameter changes (an optimizer step, load_state_dict, an EMA swap) the
table, folds and packed weights are rebuilt before the next sampling.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor

from .cached_denoiser import CachedDenoiser, NativeCachedDenoiser, TorchCachedDenoiser
from .diffusion import ddim_steps, get_sigmas
from .diffusion.sampling import check_noise
from .nn import MoDE
from .route_table import RouteTable, check_cacheable
from .threads import ThreadGovernor

BACKENDS = ("native", "torch")
DTYPES = {"float32": torch.float32, "bfloat16": torch.bfloat16, "int8": torch.int8}


class CachedMoDE:
    """A MoDE model compiled for one sampling schedule; `.sample(cond, noise)` equals
    `mode.sample(model.eval(), cond, noise, ...)` with the same schedule.

    backend "native": each block is one mode._C call on weights packed once (fp32, bf16 or int8
    storage with per-row scales; fp32 activations and accumulation) with the folds baked in;
    int8 is native only. "torch": the same folded
    computation in PyTorch eager on weight views (the paper's cached fused MLP in PyTorch), in
    the chosen dtype; its `denoiser` is an nn.Module that torch.compile can freeze.

    threads (native): "auto" runs the kernels on torch.get_num_threads() threads while the calling
    thread gets its CPU and on one while other processes starve it (mode.threads); an int pins
    the count. The count never changes the result. The torch backend uses torch's threads.
    """

    def __init__(self, model: MoDE, steps: int = 10, schedule: str = "exponential",
                 sigma_min: float = 1e-3, sigma_max: float = 80.0, dtype: str = "float32",
                 backend: str = "native", threads: int | str = "auto"):
        check_cacheable(model)
        if dtype not in DTYPES:
            raise ValueError(f"dtype={dtype!r}: must be one of {sorted(DTYPES)}")
        if backend not in BACKENDS:
            raise ValueError(f"backend={backend!r}: must be one of {BACKENDS}")
        if dtype == "int8" and backend != "native":
            raise ValueError("dtype='int8' (int8 weights, fp32 activations) runs on the native "
                             "backend only")
        if backend != "native" and threads != "auto":
            raise ValueError(f"threads={threads!r} applies to the native backend; backend "
                             "'torch' follows torch.set_num_threads")
        if next(model.parameters()).device.type != "cpu":
            raise ValueError("compile_cached targets the CPU; move the model with .cpu() first")
        self.model = model
        self.cfg = model.cfg
        self.dtype = DTYPES[dtype]
        self.backend = backend
        self.schedule = (schedule, steps, sigma_min, sigma_max)
        self.sigmas = get_sigmas(schedule, steps, sigma_min, sigma_max)
        self.rebuilds = 0
        self.governor = ThreadGovernor(threads) if backend == "native" else None
        self._build()

    def _weights_fingerprint(self) -> tuple:
        # _version bumps on every in-place write (optimizer step, load_state_dict's copy_);
        # data_ptr changes when a parameter's storage is swapped (EMA swap, .data = ...).
        return tuple((p.data_ptr(), p._version) for p in self.model.parameters())

    def _build(self) -> None:
        self.table = RouteTable.build(self.model, self.sigmas)
        kind = NativeCachedDenoiser if self.backend == "native" else TorchCachedDenoiser
        self.denoiser: CachedDenoiser = kind(self.model, self.table, self.dtype)
        self.nbytes = getattr(self.denoiser, "nbytes", 0)   # bytes of packed native weights
        self._fingerprint = self._weights_fingerprint()

    def refresh(self) -> bool:
        """Rebuild the table and folds if the model's weights changed; True when rebuilt."""
        if self._weights_fingerprint() == self._fingerprint:
            return False
        self._build()
        self.rebuilds += 1
        return True

    @property
    def layers(self) -> list[Any]:
        """The native blocks (backend "native"), one callable per transformer block."""
        return getattr(self.denoiser, "native", [])

    def sample(self, cond: dict[str, Tensor], noise: Tensor) -> Tensor:
        """noise: standard normal [B, chunk, action_dim] -> actions [B, chunk, action_dim]."""
        check_noise(self.cfg, noise)
        self.model.check_inputs(noise, torch.zeros(noise.shape[0]), cond)
        self.refresh()
        with torch.inference_mode():
            cond_tokens = self.denoiser.cond_tokens(cond)
            return ddim_steps(lambda x, i: self._step(x, cond_tokens, i),
                              noise * self.sigmas[0].item(), self.sigmas)

    def _step(self, x: Tensor, cond_tokens: Tensor, i: int) -> Tensor:
        """D(x; sigma_i) on the governor's thread count (native) or torch's (torch backend)."""
        if self.governor is None:
            return self.denoiser(x, cond_tokens, i)
        with self.governor.measure() as n:
            return self.denoiser(x, cond_tokens, i, n)

    def __repr__(self) -> str:
        name, steps, lo, hi = self.schedule
        return (f"CachedMoDE(schedule={name!r}, steps={steps}, sigma=[{lo}, {hi}], "
                f"dtype={str(self.dtype).replace('torch.', '')}, backend={self.backend!r})")


def compile_cached(model: Any, steps: int | None = None, schedule: str | None = None,
                   sigma_min: float | None = None, sigma_max: float | None = None,
                   dtype: str = "float32", backend: str = "native",
                   threads: int | str = "auto") -> Any:
    """Precompute the experts of every denoising step and return a fast inference object.

    For a MoDE model: a CachedMoDE (schedule defaults: 10 steps, exponential, sigma in
    [1e-3, 80]). For a MoDEPolicy: a CachedPolicy with the same predict_action_chunk /
    select_action, whose schedule defaults to the policy's own sampling settings. Raises
    NotCacheableError (a ValueError) for token routing instead of silently falling back.
    """
    from .policy import CachedPolicy, MoDEPolicy
    if isinstance(model, MoDEPolicy):
        return CachedPolicy(model, steps=steps, schedule=schedule, sigma_min=sigma_min,
                            sigma_max=sigma_max, dtype=dtype, backend=backend, threads=threads)
    return CachedMoDE(model, steps=10 if steps is None else steps,
                      schedule=schedule or "exponential",
                      sigma_min=1e-3 if sigma_min is None else sigma_min,
                      sigma_max=80.0 if sigma_max is None else sigma_max,
                      dtype=dtype, backend=backend, threads=threads)
