"""Normalisation statistics: actions min-max to [-1, 1], states mean-std or min-max to [-1, 1]
(the policy's state_norm); saved with the policy.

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
    state_min: dict[str, Tensor] = field(default_factory=dict)   # for state_norm="min_max"
    state_max: dict[str, Tensor] = field(default_factory=dict)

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
        ranged = {k for k in keys if all(k in m.state_min for m in members)}
        return cls(pad([m.action_min for m in members], -1.0),
                   pad([m.action_max for m in members], 1.0),
                   {k: pad([m.state_mean[k] for m in members], 0.0) for k in keys},
                   {k: pad([m.state_std[k] for m in members], 1.0) for k in keys},
                   torch.tensor([m.action_min.shape[0] for m in members]),
                   {k: torch.tensor([m.state_mean[k].shape[0] for m in members]) for k in keys},
                   {k: pad([m.state_min[k] for m in members], -1.0) for k in ranged},
                   {k: pad([m.state_max[k] for m in members], 1.0) for k in ranged})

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

        def rows(d: dict[str, Tensor]) -> dict[str, Tensor]:
            return {k: v[m, : int(self.state_dims[k][m])].clone() for k, v in d.items()}
        return NormStats(self.action_min[m, :a].clone(), self.action_max[m, :a].clone(),
                         rows(self.state_mean), rows(self.state_std),
                         state_min=rows(self.state_min), state_max=rows(self.state_max))

    @staticmethod
    def action_range(dataset: DemoDataset) -> tuple[np.ndarray | None, np.ndarray | None]:
        """Per action dimension, the smallest and largest demonstrated value (None, None for
        a dataset without actions)."""
        lo = hi = None
        for a in dataset.iter_arrays("actions"):
            lo = a.min(0) if lo is None else np.minimum(lo, a.min(0))
            hi = a.max(0) if hi is None else np.maximum(hi, a.max(0))
        return lo, hi

    @staticmethod
    def binary_action_dims(dataset: DemoDataset) -> list[int]:
        """The action dimensions whose every demonstrated value is that dimension's minimum or
        maximum, the two being different (a gripper commanded open or closed): what
        PolicyConfig.binary_actions snaps."""
        lo, hi = NormStats.action_range(dataset)
        if lo is None:
            return []
        two = lo < hi
        for a in dataset.iter_arrays("actions"):
            two &= ((a == lo) | (a == hi)).all(0)
        return [int(d) for d in np.flatnonzero(two)]

    @classmethod
    def compute(cls, dataset: DemoDataset, state_keys: list[str]) -> "NormStats":
        lo, hi = cls.action_range(dataset)
        mean, std, smin, smax = {}, {}, {}, {}
        for key in state_keys:
            n, s1, s2, x_lo, x_hi = 0, 0.0, 0.0, None, None
            for x in dataset.iter_arrays(key):
                x = x.reshape(len(x), -1)
                n, s1, s2 = n + len(x), s1 + x.sum(0), s2 + (x * x).sum(0)
                x_lo = x.min(0) if x_lo is None else np.minimum(x_lo, x.min(0))
                x_hi = x.max(0) if x_hi is None else np.maximum(x_hi, x.max(0))
            m = s1 / n
            mean[key] = torch.tensor(m, dtype=torch.float32)
            std[key] = torch.tensor(np.sqrt(np.maximum(s2 / n - m * m, 0.0)), dtype=torch.float32)
            smin[key] = torch.tensor(x_lo, dtype=torch.float32)
            smax[key] = torch.tensor(x_hi, dtype=torch.float32)
        return cls(torch.tensor(lo, dtype=torch.float32), torch.tensor(hi, dtype=torch.float32),
                   mean, std, state_min=smin, state_max=smax)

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
                   {k: get(f, "std") for k, f in state_features.items()},
                   state_min={k: get(f, "min") for k, f in state_features.items()},
                   state_max={k: get(f, "max") for k, f in state_features.items()})

    def normalize_actions(self, a: Tensor, member: Member = None) -> Tensor:
        lo, hi = self._row(self.action_min, member, a), self._row(self.action_max, member, a)
        return 2 * (a - lo) / (hi - lo).clamp_min(MIN_RANGE) - 1

    def unnormalize_actions(self, a: Tensor, member: Member = None) -> Tensor:
        lo, hi = self._row(self.action_min, member, a), self._row(self.action_max, member, a)
        return (a + 1) / 2 * (hi - lo).clamp_min(MIN_RANGE) + lo

    def action_midpoint(self, member: Member = None) -> Tensor:
        """[A] ([B, A] for a mixture's [B] members): the middle of each action dimension's
        range, the point snap_actions rounds at."""
        like = self.action_min.new_empty(1, 1)
        return (self._row(self.action_min, member, like) +
                self._row(self.action_max, member, like)) / 2

    def snap_actions(self, a: Tensor, dims: list[int], member: Member = None) -> Tensor:
        """Un-normalised actions with each dimension in `dims` set to the nearer end of its
        range (a gripper that the demonstrations only open or close: a diffusion sample near a
        switch lands in between, a half-closed grip)."""
        if not dims:
            return a
        lo, hi = self._row(self.action_min, member, a), self._row(self.action_max, member, a)
        out = a.clone()
        for d in dims:
            out[..., d] = torch.where(a[..., d] >= (lo[..., d] + hi[..., d]) / 2, hi[..., d],
                                      lo[..., d])
        return out

    def state_affine(self, key: str, norm: str = "mean_std", min_scale: float | None = None
                     ) -> tuple[Tensor, Tensor]:
        """(shift, scale) with normalised = (x - shift) / scale: (mean, std) for "mean_std";
        the range's centre and half-width for "min_max" (to [-1, 1], as the actions). A scale
        below `min_scale` is raised to it (a dimension that barely moves in the data, such as a
        resting object's orientation, would otherwise turn a small push into a huge input);
        None keeps the defaults, MIN_STD for "mean_std" and MIN_RANGE / 2 for "min_max"."""
        if key not in self.state_mean:
            raise KeyError(f"no normalisation statistics for state {key!r}; have "
                           f"{sorted(self.state_mean)}")
        if norm == "mean_std":
            return self.state_mean[key], self.state_std[key].clamp_min(
                MIN_STD if min_scale is None else min_scale)
        if norm != "min_max":
            raise ValueError(f"state normalisation {norm!r}: 'mean_std' or 'min_max'")
        if key not in self.state_min:
            raise ValueError(f"state_norm='min_max' needs the state's min / max, which these "
                             f"statistics lack (computed before mode kept them); recompute them "
                             f"with NormStats.compute")
        lo, hi = self.state_min[key], self.state_max[key]
        return (hi + lo) / 2, ((hi - lo) / 2).clamp_min(
            MIN_RANGE / 2 if min_scale is None else min_scale)

    def normalize_state(self, key: str, x: Tensor, member: Member = None,
                        norm: str = "mean_std", min_scale: float | None = None) -> Tensor:
        shift, scale = self.state_affine(key, norm, min_scale)
        return (x - self._row(shift, member, x)) / self._row(scale, member, x)

    def to_tensors(self) -> dict[str, Tensor]:
        out = {"action.min": self.action_min, "action.max": self.action_max}
        for key in self.state_mean:
            out[f"state.{key}.mean"] = self.state_mean[key]
            out[f"state.{key}.std"] = self.state_std[key]
            if key in self.state_min:
                out[f"state.{key}.min"] = self.state_min[key]
                out[f"state.{key}.max"] = self.state_max[key]
        if self.is_mixture:
            out["action.dims"] = self.action_dims
            for key, dims in self.state_dims.items():
                out[f"state.{key}.dims"] = dims
        return {k: v.contiguous() for k, v in out.items()}

    @classmethod
    def from_tensors(cls, tensors: dict[str, Tensor]) -> "NormStats":
        if "action.min" not in tensors or "action.max" not in tensors:
            raise ValueError("normalisation statistics: missing action.min / action.max")
        mean, std, dims, smin, smax = {}, {}, {}, {}, {}
        kinds = {"mean": mean, "std": std, "dims": dims, "min": smin, "max": smax}
        for name, t in tensors.items():
            if name.startswith("state."):
                key, kind = name[len("state."):].rsplit(".", 1)
                if kind not in kinds:
                    raise ValueError(f"normalisation statistics: unknown entry {name!r}")
                kinds[kind][key] = t
        if set(mean) != set(std):
            raise ValueError(f"normalisation statistics: mean keys {sorted(mean)} != std keys "
                             f"{sorted(std)}")
        lo = tensors["action.min"]
        if lo.dim() == 2 and ("action.dims" not in tensors or set(dims) != set(mean)):
            raise ValueError("normalisation statistics: a mixture without its member sizes")
        if set(smin) != set(smax) or not set(smin) <= set(mean):
            raise ValueError(f"normalisation statistics: state min keys {sorted(smin)} / max "
                             f"keys {sorted(smax)} do not match the states {sorted(mean)}")
        return cls(lo, tensors["action.max"], mean, std, tensors.get("action.dims"), dims,
                   smin, smax)
