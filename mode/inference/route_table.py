"""Route table: the experts and weights of every (denoising step, layer) for one sampling schedule.

Under noise-only routing the router's decision is a function of sigma alone, so for a fixed
schedule it can be computed once and the router removed from inference (the paper's expert
caching). The table is keyed by the schedule's exact sigma values and the step index, never by a
float compared for equality, and it stores expert ids and weights, never copies of expert weights.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from ..diffusion import EDM
from ..nn import MoDE, select_experts


class NotCacheableError(ValueError):
    """The model's routing depends on token content, so it cannot be precomputed."""


def check_cacheable(model: MoDE) -> None:
    arch = getattr(getattr(model, "cfg", None), "architecture", None)
    if arch in ("dp-cnn", "dp-t"):
        raise NotCacheableError(
            f"{type(model).__name__} ({arch}) has no noise-routed experts: nothing can be "
            "precomputed per denoising step; expert caching applies to MoDE (routing='noise')")
    if not isinstance(model, MoDE):
        raise TypeError(f"expected a mode.MoDE, got {type(model).__name__}")
    if model.cfg.routing != "noise":
        raise NotCacheableError(
            f"routing={model.cfg.routing!r}: experts depend on token content, so they cannot be "
            "precomputed per denoising step; expert caching needs routing='noise'")


@dataclass(frozen=True)
class RouteTable:
    """sigmas [S + 1] float64 (the schedule, trailing 0), ids [S, L, k] int64 routed expert ids,
    weights [S, L, k] float32 renormalised router weights. A layer without a router (one routed
    expert) has ids 0 and weight 1."""

    sigmas: Tensor
    ids: Tensor
    weights: Tensor

    @property
    def steps(self) -> int:
        return self.ids.shape[0]

    def matches(self, sigmas: Tensor) -> bool:
        """True when built for exactly this schedule (bitwise equal sigma values)."""
        return self.sigmas.shape == sigmas.shape and torch.equal(self.sigmas, sigmas.to(self.sigmas))

    def lookup(self, step: int, layer: int) -> tuple[Tensor, Tensor]:
        if not 0 <= step < self.steps:
            raise IndexError(f"step {step} outside the schedule's {self.steps} steps")
        return self.ids[step, layer], self.weights[step, layer]

    @classmethod
    @torch.no_grad()
    def build(cls, model: MoDE, sigmas: Tensor) -> "RouteTable":
        """Evaluate every router at every step's sigma with deterministic top-k, as eval does."""
        check_cacheable(model)
        cfg = model.cfg
        S = len(sigmas) - 1
        dtype = next(model.parameters()).dtype
        # The same float path as the reference sampler: sigma in the model dtype, c_noise = ln/4.
        sigma = sigmas[:S].to(dtype)
        c_noise = EDM.for_model(model).scalings(sigma)[3]
        e = model.noise_emb(c_noise)                                # [S, D]
        k = cfg.routed_top_k if cfg.has_router else 1
        ids = torch.zeros(S, cfg.n_layers, k, dtype=torch.int64)
        weights = torch.ones(S, cfg.n_layers, k, dtype=torch.float32)
        for layer, block in enumerate(model.blocks):
            router = block.moe.router
            if router is not None:
                ids[:, layer], w = select_experts(router(e), k, sample=False)
                weights[:, layer] = w.float()
        return cls(sigmas.detach().to(torch.float64).clone(), ids, weights)

    def usage(self) -> Tensor:
        """[L, E] how many steps use each expert in each layer (for plots of expert usage)."""
        E = int(self.ids.max()) + 1
        hits = torch.zeros(self.ids.shape[1], E, dtype=torch.int64)
        for layer in range(self.ids.shape[1]):
            hits[layer] = torch.bincount(self.ids[:, layer].flatten(), minlength=E)
        return hits
