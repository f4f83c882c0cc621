"""precision="auto": compile_cached takes the fastest compute precision whose actions stay within
a documented tolerance of the float32 path, measured on a probe of the model's own inputs.

The order, fastest first where the CPU has a vector dot kernel for it (bench/: W8A8 1.4-3.3x
float32 per chunk, bf16 compute 1.1-1.8x): "int8" (W8A8), "bfloat16", then "float32", which is
the reference and always qualifies. At the generic kernel level the int8 / bf16 dot products run
on the scalar reference, slower than float32, so only float32 is tried there.

The deviation is the largest |a - a_ref| over a probe chunk batch in the network's normalised
action space (actions in [-1, 1]), where a_ref is the PyTorch float32 sampler on the same
conditioning and noise. TOLERANCE = 0.02 is 1% of that range. A policy's probe is its own
observations' form drawn from its normalisation statistics (probe_conditioning); a bare model's
is standard normal conditioning.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Any, Callable

import torch
from torch import Tensor

from ..diffusion import Inpaint, sample
from . import native

TOLERANCE = 0.02
PRECISIONS = ("auto", "float32", "bfloat16", "int8")
FASTEST_FIRST = ("int8", "bfloat16")
log = logging.getLogger("mode")


@dataclass
class PrecisionChoice:
    """What precision="auto" (or certify) measured: the chosen compute precision, its deviation
    from float32 on the probe, the tolerance, and every candidate's deviation."""

    precision: str
    deviation: float
    tolerance: float
    tried: dict[str, float] = field(default_factory=dict)

    def __str__(self) -> str:
        return (f"precision={self.precision!r} (deviation {self.deviation:.2e} from float32 "
                f"<= {self.tolerance:g})")


def check_tolerance(tolerance: float) -> float:
    if isinstance(tolerance, bool) or not isinstance(tolerance, (int, float)) or \
            not 0 < tolerance < float("inf"):
        raise ValueError(f"tolerance={tolerance!r}: must be a positive finite number")
    return float(tolerance)


def candidates() -> list[str]:
    """The compute precisions to try, fastest first; float32 last."""
    fast = [c for c in FASTEST_FIRST if native.dot_kernel(c) != "generic"]
    return [*fast, "float32"]


def probe_conditioning(cfg: Any, batch: int = 8, seed: int = 0) -> dict[str, Tensor]:
    """Standard normal conditioning of a bare MoDE model's token layout."""
    g = torch.Generator().manual_seed(seed)
    cond = {"goal": torch.randn(batch, cfg.goal_dim, generator=g)}
    if cfg.n_obs_tokens:
        cond["obs"] = torch.randn(batch, cfg.n_obs_tokens, cfg.obs_dim, generator=g)
    return cond


def probe_noise(cfg: Any, batch: int, seed: int = 0) -> Tensor:
    g = torch.Generator().manual_seed(seed + 1)
    return torch.randn(batch, cfg.action_horizon, cfg.action_dim, generator=g)


def deviation(a: Tensor, ref: Tensor) -> float:
    return float((a.double() - ref.double()).abs().max())


def reference(model: Any, schedule: tuple, cond: dict[str, Tensor], noise: Tensor,
              inpaint: Inpaint | None = None) -> Tensor:
    """The float32 PyTorch sampler's normalised actions (what every precision is held to)."""
    name, steps, lo, hi = schedule
    was_training = model.training
    model.eval()
    try:
        return sample(model, cond, noise, steps=steps, schedule=name, sigma_min=lo, sigma_max=hi,
                      inpaint=inpaint)
    finally:
        model.train(was_training)


def choose(build: Callable[[str], Any], model: Any, schedule: tuple, cond: dict[str, Tensor],
           tolerance: float) -> tuple[Any, PrecisionChoice]:
    """(the compiled model of the fastest qualifying precision, what was measured). `build(c)`
    compiles the model at compute precision c."""
    noise = probe_noise(model.cfg, next(iter(cond.values())).shape[0])
    ref = reference(model, schedule, cond, noise)
    tried: dict[str, float] = {}
    for precision in candidates():
        fast = build(precision)
        tried[precision] = deviation(fast.sample(cond, noise), ref)
        if tried[precision] <= tolerance or precision == "float32":
            choice = PrecisionChoice(precision, tried[precision], tolerance, tried)
            log.info("compile_cached: precision='auto' chose %s; tried %s", choice,
                     {k: f"{v:.2e}" for k, v in tried.items()})
            return fast, choice
    raise AssertionError("unreachable: float32 always qualifies")


def certify_failure(precision: str, dev: float, tolerance: float) -> ValueError:
    return ValueError(f"compile_cached(certify=True): compute={precision!r} deviates from float32 "
                      f"by {dev:.3e} on this observation's chunk (normalised actions), more than "
                      f"the tolerance {tolerance:g}; compile with precision='float32' (or a larger "
                      "tolerance)")
