"""Sampling schedules and the DDIM sampler (first-order probability-flow ODE step)."""

from __future__ import annotations

import math
from typing import Any, Callable

import torch
from torch import Tensor

from .edm import EDM
from .rtc import Inpaint

SCHEDULES = ("exponential", "karras", "linear")


def get_sigmas(schedule: str = "exponential", steps: int = 10, sigma_min: float = 1e-3,
               sigma_max: float = 80.0, rho: float = 7.0) -> Tensor:
    """Noise levels [steps + 1] (float64), decreasing from sigma_max to sigma_min, then a trailing 0.

    exponential: exp(linspace(ln max, ln min)); karras: rho-spaced (rho = 7); linear: linspace.
    """
    if schedule not in SCHEDULES:
        raise ValueError(f"schedule={schedule!r}: must be one of {SCHEDULES}")
    if isinstance(steps, bool) or not isinstance(steps, int) or steps < 1:
        raise ValueError(f"steps={steps!r}: must be a positive integer")
    if not 0 < sigma_min <= sigma_max or not math.isfinite(sigma_max):
        raise ValueError(f"need 0 < sigma_min <= sigma_max < inf, got sigma_min={sigma_min}, "
                         f"sigma_max={sigma_max}")
    t = torch.linspace(0, 1, steps, dtype=torch.float64) if steps > 1 else \
        torch.zeros(1, dtype=torch.float64)
    if schedule == "exponential":
        sigmas = (math.log(sigma_max) + t * (math.log(sigma_min) - math.log(sigma_max))).exp()
    elif schedule == "karras":
        a, b = sigma_max ** (1 / rho), sigma_min ** (1 / rho)
        sigmas = (a + t * (b - a)) ** rho
    else:
        sigmas = sigma_max + t * (sigma_min - sigma_max)
    sigmas[-1], sigmas[0] = sigma_min, sigma_max      # exact endpoints despite exp(log(.))
    return torch.cat([sigmas, sigmas.new_zeros(1)])


def ddim(denoiser: Callable[[Tensor, Tensor], Tensor], x: Tensor, sigmas: Tensor,
         inpaint: Inpaint | None = None) -> Tensor:
    """Integrate from x at sigmas[0] down the schedule: x <- (s'/s) x + (1 - s'/s) D(x; s).

    `denoiser(x, sigma [B])` returns D(x; sigma). The last step (s' = 0) returns D. Deterministic:
    no noise is added, no clipping, no guidance. `inpaint`: as for ddim_steps.
    """
    B = x.shape[0]
    return ddim_steps(lambda x, i: denoiser(x, torch.full((B,), float(sigmas[i]), dtype=x.dtype,
                                                           device=x.device)), x, sigmas, inpaint)


def ddim_steps(denoise_step: Callable[[Tensor, int], Tensor], x: Tensor, sigmas: Tensor,
               inpaint: Inpaint | None = None) -> Tensor:
    """ddim with a denoiser addressed by step index, denoise_step(x, i) = D(x; sigmas[i]) (the
    cached model, whose constants are per step). `inpaint` pins a prefix of the chunk at every
    noise level, the start included (real-time chunking, mode.diffusion.rtc)."""
    if inpaint is not None:
        x = inpaint.apply(x, float(sigmas[0]))
    for i in range(len(sigmas) - 1):
        s, s_next = float(sigmas[i]), float(sigmas[i + 1])
        d = denoise_step(x, i)
        if s_next == 0.0:
            x = d
        else:
            r = s_next / s
            x = r * x + (1 - r) * d
        if inpaint is not None:
            x = inpaint.apply(x, s_next)
    return x


def check_noise(cfg: Any, noise: Tensor) -> None:
    """Raise ValueError unless noise is a finite float tensor [B, chunk, action_dim]."""
    expected = (cfg.action_horizon, cfg.action_dim)
    if not isinstance(noise, Tensor) or noise.dim() != 3 or tuple(noise.shape[1:]) != expected:
        raise ValueError(f"noise: expected [B, {expected[0]}, {expected[1]}], got "
                         f"{tuple(noise.shape) if isinstance(noise, Tensor) else type(noise).__name__}")
    if not noise.is_floating_point() or not torch.isfinite(noise).all():
        raise ValueError("noise: must be a finite floating-point tensor")


def check_finite(tensors: dict[str, Any], what: str = "cond") -> None:
    """Raise ValueError naming the key and the first batch indices where a floating tensor of
    `tensors` holds NaN or inf (a robot must never act on them). One isfinite pass per tensor:
    a few microseconds for the conditioning of a chunk."""
    for key, t in tensors.items():
        if isinstance(t, Tensor) and t.is_floating_point():
            rows = nonfinite_rows(t)
            if rows:
                raise ValueError(f"{what}[{key!r}]: contains NaN or inf at batch index "
                                 f"{rows if len(rows) > 1 else rows[0]}")


def check_finite_actions(actions: Tensor) -> Tensor:
    """The output guard: a non-finite action is an error, never returned."""
    rows = nonfinite_rows(actions)
    if rows:
        raise FloatingPointError(f"sampling produced NaN or inf actions at batch index {rows} "
                                 "(non-finite weights?); refusing to return them")
    return actions


def nonfinite_rows(t: Tensor, most: int = 5) -> list[int]:
    """The first `most` batch indices (dim 0) where `t` holds NaN or inf; [] when finite."""
    bad = ~torch.isfinite(t)
    if not bool(bad.any()):
        return []
    return bad.reshape(t.shape[0], -1).any(dim=1).nonzero().flatten()[:most].tolist()


def sample(model: Any, cond: dict[str, Tensor], noise: Tensor, steps: int = 10,
           schedule: str = "exponential", sigma_min: float = 1e-3, sigma_max: float = 80.0,
           edm: EDM | None = None, inpaint: Inpaint | None = None) -> Tensor:
    """Reference DDIM sampling of action chunks with a MoDE model in eval mode.

    noise: standard normal [B, chunk, action_dim]; it is scaled by sigma_max here. Returns actions
    [B, chunk, action_dim]. The same noise always gives the same actions. A NaN or inf in the
    conditioning is a ValueError naming the key and batch index; non-finite actions are an
    error, never returned. `inpaint` pins a prefix (real-time chunking, mode.diffusion.rtc).
    """
    if getattr(model, "training", False):
        raise ValueError("sample: the model is in training mode (dropout, sampled routing); "
                         "call model.eval() first")
    check_noise(model.cfg, noise)
    if isinstance(cond, dict):
        check_finite(cond)
    edm = edm or EDM.for_model(model)
    sigmas = get_sigmas(schedule, steps, sigma_min, sigma_max)
    if inpaint is not None and inpaint.trained:
        cond = {**cond, "prefix": inpaint.flags()}
    with torch.inference_mode():
        return check_finite_actions(ddim(lambda x, s: edm.denoise(model, x, s, cond)[0],
                                         noise * sigmas[0].item(), sigmas, inpaint))


def medoid(chunks: Tensor) -> Tensor:
    """[B, N, chunk, action_dim] -> [B, chunk, action_dim]: per batch row, the one of its N
    sampled chunks whose summed Euclidean distance to the other N - 1 is least (ties: the first).
    A sample of the policy, never an average of several: averaging chunks that disagree (a
    gripper closing now in one, two steps later in another) gives an action none of them takes."""
    if chunks.dim() != 4:
        raise ValueError(f"medoid: expected [B, N, chunk, action_dim], got {tuple(chunks.shape)}")
    flat = chunks.reshape(chunks.shape[0], chunks.shape[1], -1)
    best = torch.cdist(flat, flat).sum(-1).argmin(-1)                    # [B]
    return chunks[torch.arange(chunks.shape[0], device=chunks.device), best]
