"""Normalisation statistics: actions min-max to [-1, 1], states mean-std; saved with the policy.

Statistics are computed once by streaming the demonstrations (no full load) and travel with the
checkpoint; a policy without them refuses to run instead of silently acting un-normalised.

A dataset mixture keeps one row of statistics per member (`NormStats.stack`): tensors [M, A] and
[M, S] padded to the largest sizes, with the members' real sizes in `action_dims` / `state_dims`.
Padded entries normalise as the identity (min -1, max 1; mean 0, std 1), so zero padding stays
zero; every call then names the member of each sample (`member`: an int or [B] ids).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch
from torch import Tensor

from .hdf5 import DemoDataset

MIN_RANGE = 1e-4   # a constant action dimension maps to 0, not to a division by ~0
MIN_STD = 1e-4


Member = "int | Tensor | None"


@dataclass
class NormStats:
    action_min: Tensor                                       # [A] or [M, A]
    action_max: Tensor                                       # [A] or [M, A]
    state_mean: dict[str, Tensor] = field(default_factory=dict)
    state_std: dict[str, Tensor] = field(default_factory=dict)
    action_dims: Tensor | None = None                        # [M] real sizes (mixtures)
    state_dims: dict[str, Tensor] = field(default_factory=dict)

    @property
    def n_members(self) -> int:
        return 1 if self.action_min.dim() == 1 else self.action_min.shape[0]

    @property
    def is_mixture(self) -> bool:
        return self.action_min.dim() == 2

    @classmethod
    def stack(cls, members: list["NormStats"]) -> "NormStats":
        """One row per member, padded to the largest action and state sizes."""
        if not members or any(m.is_mixture for m in members):
            raise ValueError("NormStats.stack: give one or more single-dataset statistics")
        keys = set(members[0].state_mean)
        if any(set(m.state_mean) != keys for m in members):
            raise ValueError("NormStats.stack: the members have different state keys "
                             f"{[sorted(m.state_mean) for m in members]}")

        def pad(ts: list[Tensor], fill: float) -> Tensor:
            n = max(t.shape[0] for t in ts)
            return torch.stack([torch.cat([t, t.new_full((n - t.shape[0],), fill)]) for t in ts])
        return cls(pad([m.action_min for m in members], -1.0),
                   pad([m.action_max for m in members], 1.0),
                   {k: pad([m.state_mean[k] for m in members], 0.0) for k in keys},
                   {k: pad([m.state_std[k] for m in members], 1.0) for k in keys},
                   torch.tensor([m.action_min.shape[0] for m in members]),
                   {k: torch.tensor([m.state_mean[k].shape[0] for m in members]) for k in keys})

    def _row(self, t: Tensor, member: Member, like: Tensor) -> Tensor:
        """The statistics row(s) for `member`, shaped to broadcast against `like` [B, ..., n]."""
        if t.dim() == 1:
            return t.to(like)
        if member is None:
            raise ValueError(f"these statistics cover a mixture of {self.n_members} datasets: "
                             "name the dataset of each sample (dataset_id)")
        ids = torch.as_tensor(member, dtype=torch.long)
        if ids.dim() == 0:
            return t[ids].to(like)
        if ids.min() < 0 or ids.max() >= self.n_members:
            raise ValueError(f"dataset_id {ids.tolist()} outside the {self.n_members} members")
        rows = t[ids].to(like)                                    # [B, n]
        return rows.view(rows.shape[0], *([1] * (like.dim() - 2)), rows.shape[-1])

    def action_dim_mask(self, member: Member, batch: int) -> Tensor | None:
        """[B, A] 1 on each sample's real action dimensions (None for one dataset)."""
        if not self.is_mixture:
            return None
        if member is None:
            raise ValueError("mixture statistics: dataset_id is required")
        ids = torch.as_tensor(member, dtype=torch.long).expand(batch)
        A = self.action_min.shape[-1]
        return (torch.arange(A).unsqueeze(0) < self.action_dims[ids].unsqueeze(1)).float()

    def member(self, m: int) -> "NormStats":
        """The statistics of member m at its real sizes (to fine-tune or deploy on it)."""
        if not self.is_mixture:
            if m != 0:
                raise ValueError(f"member {m}: these statistics have one dataset")
            return self
        a = int(self.action_dims[m])
        return NormStats(self.action_min[m, :a].clone(), self.action_max[m, :a].clone(),
                         {k: v[m, : int(self.state_dims[k][m])].clone()
                          for k, v in self.state_mean.items()},
                         {k: v[m, : int(self.state_dims[k][m])].clone()
                          for k, v in self.state_std.items()})

    @classmethod
    def compute(cls, dataset: DemoDataset, state_keys: list[str]) -> "NormStats":
        lo = hi = None
        for a in dataset.iter_arrays("actions"):
            lo = a.min(0) if lo is None else np.minimum(lo, a.min(0))
            hi = a.max(0) if hi is None else np.maximum(hi, a.max(0))
        mean, std = {}, {}
        for key in state_keys:
            n, s1, s2 = 0, 0.0, 0.0
            for x in dataset.iter_arrays(key):
                x = x.reshape(len(x), -1)
                n, s1, s2 = n + len(x), s1 + x.sum(0), s2 + (x * x).sum(0)
            m = s1 / n
            mean[key] = torch.tensor(m, dtype=torch.float32)
            std[key] = torch.tensor(np.sqrt(np.maximum(s2 / n - m * m, 0.0)), dtype=torch.float32)
        return cls(torch.tensor(lo, dtype=torch.float32), torch.tensor(hi, dtype=torch.float32),
                   mean, std)

    @classmethod
    def from_lerobot(cls, stats: dict, state_features: dict[str, str]) -> "NormStats":
        """From a LeRobot meta/stats.json ({feature: {min, max, mean, std, ...}}): actions from
        "action", each state key from its feature (e.g. {"state": "observation.state"})."""
        def get(feature: str, kind: str) -> Tensor:
            try:
                return torch.tensor(stats[feature][kind], dtype=torch.float32).reshape(-1)
            except KeyError:
                raise ValueError(f"LeRobot statistics have no {feature}/{kind}; they cover "
                                 f"{sorted(stats)}") from None
        return cls(get("action", "min"), get("action", "max"),
                   {k: get(f, "mean") for k, f in state_features.items()},
                   {k: get(f, "std") for k, f in state_features.items()})

    def normalize_actions(self, a: Tensor, member: Member = None) -> Tensor:
        lo, hi = self._row(self.action_min, member, a), self._row(self.action_max, member, a)
        return 2 * (a - lo) / (hi - lo).clamp_min(MIN_RANGE) - 1

    def unnormalize_actions(self, a: Tensor, member: Member = None) -> Tensor:
        lo, hi = self._row(self.action_min, member, a), self._row(self.action_max, member, a)
        return (a + 1) / 2 * (hi - lo).clamp_min(MIN_RANGE) + lo

    def normalize_state(self, key: str, x: Tensor, member: Member = None) -> Tensor:
        if key not in self.state_mean:
            raise KeyError(f"no normalisation statistics for state {key!r}; have "
                           f"{sorted(self.state_mean)}")
        mean = self._row(self.state_mean[key], member, x)
        std = self._row(self.state_std[key], member, x)
        return (x - mean) / std.clamp_min(MIN_STD)

    def to_tensors(self) -> dict[str, Tensor]:
        out = {"action.min": self.action_min, "action.max": self.action_max}
        for key in self.state_mean:
            out[f"state.{key}.mean"] = self.state_mean[key]
            out[f"state.{key}.std"] = self.state_std[key]
        if self.is_mixture:
            out["action.dims"] = self.action_dims
            for key, dims in self.state_dims.items():
                out[f"state.{key}.dims"] = dims
        return {k: v.contiguous() for k, v in out.items()}

    @classmethod
    def from_tensors(cls, tensors: dict[str, Tensor]) -> "NormStats":
        if "action.min" not in tensors or "action.max" not in tensors:
            raise ValueError("normalisation statistics: missing action.min / action.max")
        mean, std, dims = {}, {}, {}
        for name, t in tensors.items():
            if name.startswith("state."):
                key, kind = name[len("state."):].rsplit(".", 1)
                {"mean": mean, "std": std, "dims": dims}[kind][key] = t
        if set(mean) != set(std):
            raise ValueError(f"normalisation statistics: mean keys {sorted(mean)} != std keys "
                             f"{sorted(std)}")
        lo = tensors["action.min"]
        if lo.dim() == 2 and ("action.dims" not in tensors or set(dims) != set(mean)):
            raise ValueError("normalisation statistics: a mixture without its member sizes")
        return cls(lo, tensors["action.max"], mean, std, tensors.get("action.dims"), dims)
