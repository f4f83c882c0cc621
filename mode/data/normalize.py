"""Normalisation statistics: actions min-max to [-1, 1], states mean-std; saved with the policy.

Statistics are computed once by streaming the demonstrations (no full load) and travel with the
checkpoint; a policy without them refuses to run instead of silently acting un-normalised.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch
from torch import Tensor

from .hdf5 import DemoDataset

MIN_RANGE = 1e-4   # a constant action dimension maps to 0, not to a division by ~0
MIN_STD = 1e-4


@dataclass
class NormStats:
    action_min: Tensor                                       # [A]
    action_max: Tensor                                       # [A]
    state_mean: dict[str, Tensor] = field(default_factory=dict)
    state_std: dict[str, Tensor] = field(default_factory=dict)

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

    def normalize_actions(self, a: Tensor) -> Tensor:
        lo, hi = self.action_min.to(a), self.action_max.to(a)
        return 2 * (a - lo) / (hi - lo).clamp_min(MIN_RANGE) - 1

    def unnormalize_actions(self, a: Tensor) -> Tensor:
        lo, hi = self.action_min.to(a), self.action_max.to(a)
        return (a + 1) / 2 * (hi - lo).clamp_min(MIN_RANGE) + lo

    def normalize_state(self, key: str, x: Tensor) -> Tensor:
        if key not in self.state_mean:
            raise KeyError(f"no normalisation statistics for state {key!r}; have "
                           f"{sorted(self.state_mean)}")
        return (x - self.state_mean[key].to(x)) / self.state_std[key].to(x).clamp_min(MIN_STD)

    def to_tensors(self) -> dict[str, Tensor]:
        out = {"action.min": self.action_min, "action.max": self.action_max}
        for key in self.state_mean:
            out[f"state.{key}.mean"] = self.state_mean[key]
            out[f"state.{key}.std"] = self.state_std[key]
        return {k: v.contiguous() for k, v in out.items()}

    @classmethod
    def from_tensors(cls, tensors: dict[str, Tensor]) -> "NormStats":
        if "action.min" not in tensors or "action.max" not in tensors:
            raise ValueError("normalisation statistics: missing action.min / action.max")
        mean, std = {}, {}
        for name, t in tensors.items():
            if name.startswith("state."):
                key, kind = name[len("state."):].rsplit(".", 1)
                (mean if kind == "mean" else std)[key] = t
        if set(mean) != set(std):
            raise ValueError(f"normalisation statistics: mean keys {sorted(mean)} != std keys "
                             f"{sorted(std)}")
        return cls(tensors["action.min"], tensors["action.max"], mean, std)
