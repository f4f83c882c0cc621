"""The training batches: a torch DataLoader over the step's index lists, so workers read and
collate ahead while the order stays a function of (seed, step) whatever the worker count.

The index lists come from `step_indices` (a shuffled epoch order for one dataset, a weighted
draw per step for a mixture); the trainer walks the same lists itself to know the data-order
state of every step it has consumed (what a checkpoint saves), so prefetching never shifts it.
"""

from __future__ import annotations

from functools import partial
from typing import Any, Iterator

import torch
from torch.utils.data import DataLoader, Sampler

from ..data import collate


def batches(n: int, batch_size: int, seed: int, epoch: int, pos: int
            ) -> Iterator[tuple[list[int], int, int]]:
    """Deterministic shuffled batches from (epoch, pos): yields (indices, epoch', pos') where
    (epoch', pos') is the state after the batch. Partial batches at an epoch end are dropped."""
    if n < batch_size:
        raise ValueError(f"the dataset has {n} windows, fewer than batch_size={batch_size}")
    while True:
        perm = torch.randperm(n, generator=torch.Generator().manual_seed(seed * 1_000_003 + epoch))
        while pos + batch_size <= n:
            idx = perm[pos: pos + batch_size].tolist()
            pos += batch_size
            yield idx, epoch, pos
        epoch, pos = epoch + 1, 0


def step_indices(dataset: Any, batch_size: int, seed: int, epoch: int, pos: int, draw: int
                 ) -> Iterator[tuple[list[int], int, int]]:
    """(global batch indices, epoch', pos') of every micro-batch from a state: a mixture draws
    by weight as a function of (seed, draw number), one dataset walks its shuffled epochs."""
    if hasattr(dataset, "batch_indices"):                 # a MixtureDataset
        while True:
            yield dataset.batch_indices(batch_size, seed, draw), epoch, pos
            draw += 1
    yield from batches(len(dataset), batch_size, seed, epoch, pos)


class ShardSampler(Sampler):
    """This process's shard [lo, hi) of every global batch of step_indices, for a DataLoader."""

    def __init__(self, stream: Iterator[tuple[list[int], int, int]], lo: int, hi: int):
        self.stream, self.lo, self.hi = stream, lo, hi

    def __iter__(self) -> Iterator[list[int]]:
        for idx, _, _ in self.stream:
            yield idx[self.lo: self.hi]


def make_loader(dataset: Any, config: Any, stream: Iterator, lo: int, hi: int,
                num_workers: int, pin_memory: bool) -> Iterator[dict[str, Any]]:
    """An endless iterator of collated shards; workers (if any) stay up for the whole run."""
    # Its own generator: a loader draws a base seed when it starts, and from the global RNG
    # that draw would shift the dropout masks of a resumed run against the uninterrupted one.
    return iter(DataLoader(dataset, batch_sampler=ShardSampler(stream, lo, hi),
                           collate_fn=partial(collate, config=config), num_workers=num_workers,
                           pin_memory=pin_memory, persistent_workers=num_workers > 0,
                           prefetch_factor=2 if num_workers > 0 else None,
                           generator=torch.Generator().manual_seed(0)))
