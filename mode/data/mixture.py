"""Several demonstration files trained together, as in the paper's pretraining.

Each training sample first picks a member with probability proportional to its weight, then a
uniform window of that member; the draw is a function of (seed, step), so a resumed run samples
what the uninterrupted one would. Members may differ in action and state sizes: items are padded
with zeros to the largest sizes (after normalisation padded entries stay zero, see NormStats),
the loss ignores padded action dimensions (NormStats.action_dim_mask) and every item carries its
member index as "dataset_id", which selects that member's own normalisation statistics.
"""

from __future__ import annotations

from typing import Any

import torch
import torch.nn.functional as F

from .hdf5 import DatasetError, DemoDataset
from .normalize import NormStats


class MixtureDataset:
    def __init__(self, members: list[DemoDataset], weights: list[float] | None = None,
                 ids: list[int] | None = None, pad_to: dict[str, int] | None = None):
        """`ids`: the dataset_id each member trains as (default 0..M-1; a single member given
        ids=[k] fine-tunes a mixture policy on its member k). `pad_to`: {"actions": A, obs key:
        size} for a policy whose padded sizes are larger than these members'."""
        if not members:
            raise DatasetError("a mixture needs at least one dataset")
        weights = [1.0] * len(members) if weights is None else [float(w) for w in weights]
        if len(weights) != len(members) or any(not w > 0 for w in weights):
            raise ValueError(f"mixture weights {weights}: one positive weight per dataset")
        keys = [sorted(m.obs_keys) for m in members]
        if any(k != keys[0] for k in keys):
            raise DatasetError(f"mixture members read different observation keys {keys}")
        if len({m.chunk for m in members}) != 1:
            raise DatasetError("mixture members use different chunk lengths")
        self.members, self.ids = members, list(range(len(members))) if ids is None else list(ids)
        total = sum(weights)
        self.weights = [w / total for w in weights]
        self.chunk, self.obs_keys = members[0].chunk, members[0].obs_keys
        self.goal_key = members[0].goal_key
        self.action_dim = max(m.action_dim for m in members)
        self.obs_shapes = {k: max((m.obs_shapes[k] for m in members), key=lambda s: s[-1])
                           for k in self.obs_keys}
        for key, size in (pad_to or {}).items():
            have = self.action_dim if key == "actions" else self.obs_shapes[key][-1]
            if size < have:
                raise DatasetError(f"mixture: {key} of size {have} does not fit the policy's "
                                   f"{size}")
            if key == "actions":
                self.action_dim = size
            else:
                self.obs_shapes[key] = (size,)
        self.offsets = [0]
        for m in members:
            self.offsets.append(self.offsets[-1] + len(m))
        self.instructions = {f"{i}/{name}": text for i, m in enumerate(members)
                             for name, text in m.instructions.items()}
        self.path = ",".join(m.path for m in members)

    def __len__(self) -> int:
        return self.offsets[-1]

    def locate(self, i: int) -> tuple[int, int]:
        for m in range(len(self.members)):
            if i < self.offsets[m + 1]:
                return m, i - self.offsets[m]
        raise IndexError(i)

    def __getitem__(self, i: int) -> dict[str, Any]:
        m, j = self.locate(i)
        item = self.members[m][j]
        item["actions"] = F.pad(item["actions"], (0, self.action_dim - item["actions"].shape[-1]))
        for key, shape in self.obs_shapes.items():
            x = item["obs"][key]
            if len(shape) == 1 and x.shape[-1] < shape[0]:          # low-dimensional states
                item["obs"][key] = F.pad(x.float(), (0, shape[0] - x.shape[-1]))
        if "goal_state" in item:
            item["goal_state"] = F.pad(item["goal_state"], (0, self.obs_shapes[self.goal_key][0]
                                                            - item["goal_state"].shape[-1]))
        item["dataset_id"] = self.ids[m]
        return item

    def batch_indices(self, batch_size: int, seed: int, step: int) -> list[int]:
        """The global indices of step `step`'s batch: members by weight, windows uniformly."""
        g = torch.Generator().manual_seed(seed * 1_000_003 + step)
        members = torch.multinomial(torch.tensor(self.weights), batch_size, replacement=True,
                                    generator=g)
        local = torch.rand(batch_size, generator=g, dtype=torch.float64)
        sizes = torch.tensor([len(m) for m in self.members], dtype=torch.float64)
        j = (local * sizes[members]).long().clamp_max(sizes[members].long() - 1)
        return (torch.tensor(self.offsets[:-1])[members] + j).tolist()

    def stats(self, state_keys: list[str]) -> NormStats:
        """Per-member statistics, stacked (one member: stacked too, so its dataset_id counts)."""
        return NormStats.stack([NormStats.compute(m, state_keys) for m in self.members])
