"""Training randomness drawn per sample of the global batch, so data-parallel shards see exactly
the numbers one process would.

A `BatchDraws` wraps the shared generator for one shard [start, stop) of a global batch of
`size` samples: each draw is made for the whole global batch (identically on every rank, which
keeps the generators in step) and the shard's rows are returned. One process is the shard
[0, size). EDM's sigma and noise and the training-time expert draws all go through it.
"""

from __future__ import annotations

import torch
from torch import Tensor


class BatchDraws:
    def __init__(self, generator: torch.Generator | None, size: int, start: int = 0,
                 stop: int | None = None, device: torch.device | str | None = None):
        """`device`: where the draws are returned (they are made on the generator's device,
        so a run draws the same numbers whatever device it trains on)."""
        stop = size if stop is None else stop
        if not 0 <= start < stop <= size:
            raise ValueError(f"BatchDraws: shard [{start}, {stop}) outside a batch of {size}")
        self.generator, self.size, self.start, self.stop = generator, size, start, stop
        self.device = device

    @property
    def local(self) -> int:
        return self.stop - self.start

    def _draw(self, fn, shape: tuple[int, ...], dtype: torch.dtype) -> Tensor:
        if shape[0] != self.local:
            raise ValueError(f"BatchDraws: a draw for {shape[0]} samples, the shard has "
                             f"{self.local}")
        device = self.generator.device if self.generator is not None else "cpu"
        full = fn((self.size, *shape[1:]), generator=self.generator, dtype=dtype, device=device)
        shard = full[self.start: self.stop]
        return shard if self.device is None else shard.to(self.device)

    def rand(self, *shape: int, dtype: torch.dtype = torch.float32) -> Tensor:
        return self._draw(torch.rand, shape, dtype)

    def randn(self, *shape: int, dtype: torch.dtype = torch.float32) -> Tensor:
        return self._draw(torch.randn, shape, dtype)


def as_draws(generator: "torch.Generator | BatchDraws | None", batch: int) -> BatchDraws:
    """A BatchDraws for a local batch of `batch` samples (a plain generator: the whole batch)."""
    if isinstance(generator, BatchDraws):
        return generator
    return BatchDraws(generator, batch)
