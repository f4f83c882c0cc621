"""Demonstrations in the robomimic / LIBERO HDF5 layout: writer, and a windowed dataset reader.

Layout (what LIBERO and robomimic files carry):
  data/                      attrs: total (samples), env_args (JSON), problem_info (JSON, LIBERO)
  data/demo_<i>/actions      [T, action_dim] float
  data/demo_<i>/obs/<key>    [T, ...] per observation key (states, images [T, H, W, 3] uint8)
  data/demo_<i>              attrs: num_samples, instruction (ours; LIBERO keeps the instruction
                             in data.attrs["problem_info"]["language_instruction"]), seed, task
Observation keys given to the reader may combine stored arrays: "joint_states+gripper_states"
concatenates them along the last axis (LIBERO stores the robot state in parts), and a camera key
"<camera>_image" reads LIBERO's "<camera>_rgb" when the file has no "<camera>_image".
The reader never loads a whole file: each item reads its slices through h5py, so files larger
than RAM work, and each DataLoader worker opens its own handle.
"""

from __future__ import annotations

import json
import os
import re
from pathlib import Path
from typing import Any, Iterable

import h5py
import numpy as np
import torch
from torch.utils.data import Dataset

DEMO = re.compile(r"^demo_(\d+)$")


class DatasetError(ValueError):
    """A demonstration file that is missing, empty, malformed or inconsistent."""


def write_demos(path: str | Path, episodes: Iterable[dict[str, Any]],
                attrs: dict[str, Any] | None = None) -> int:
    """Write episodes {"actions": [T, A], "obs": {key: [T, ...]}, "instruction": str, ...extra
    scalar attrs} atomically (temp file + rename). Returns the number of episodes written."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    total = count = 0
    with h5py.File(tmp, "w") as f:
        data = f.create_group("data")
        for i, ep in enumerate(episodes):
            actions = np.asarray(ep["actions"], dtype=np.float32)
            if actions.ndim != 2 or len(actions) == 0:
                raise DatasetError(f"episode {i}: actions must be [T > 0, action_dim], got "
                                   f"{actions.shape}")
            if not np.isfinite(actions).all():
                raise DatasetError(f"episode {i}: actions contain NaN or inf")
            g = data.create_group(f"demo_{i}")
            g.create_dataset("actions", data=actions)
            obs = g.create_group("obs")
            for key, value in ep["obs"].items():
                value = np.asarray(value)
                if len(value) != len(actions):
                    raise DatasetError(f"episode {i}: obs[{key!r}] has {len(value)} steps, "
                                       f"actions have {len(actions)}")
                chunks = (1, *value.shape[1:]) if value.ndim >= 3 else None
                obs.create_dataset(key, data=value, chunks=chunks)
            g.attrs["num_samples"] = len(actions)
            for key, value in ep.items():
                if key not in ("actions", "obs"):
                    g.attrs[key] = value
            total += len(actions)
            count += 1
        data.attrs["total"] = total
        for key, value in (attrs or {}).items():
            data.attrs[key] = value if isinstance(value, (str, int, float)) else json.dumps(value)
    os.replace(tmp, path)
    return count


def demo_names(f: h5py.File) -> list[str]:
    if "data" not in f:
        raise DatasetError(f"{f.filename}: no 'data' group (not a robomimic/LIBERO HDF5 file)")
    names = sorted((n for n in f["data"] if DEMO.match(n)), key=lambda n: int(DEMO.match(n)[1]))
    if not names:
        raise DatasetError(f"{f.filename}: no demonstrations under data/")
    return names


def instruction_of(f: h5py.File, demo: str) -> str:
    g = f["data"][demo]
    if "instruction" in g.attrs:
        return str(g.attrs["instruction"])
    info = f["data"].attrs.get("problem_info")
    if info is not None:
        try:
            return str(json.loads(info)["language_instruction"])
        except (ValueError, KeyError):
            pass
    return ""


def stored_keys(obs: h5py.Group, key: str) -> list[str]:
    """The stored arrays behind an observation key (see the module docstring), or []."""
    parts = key.split("+")
    names = []
    for part in parts:
        if part in obs:
            names.append(part)
        elif part.endswith("_image") and part[: -len("_image")] + "_rgb" in obs:
            names.append(part[: -len("_image")] + "_rgb")
        else:
            return []
    return names


def read_obs(obs: h5py.Group, key: str, index: Any) -> np.ndarray:
    """obs[key][index] for a plain or combined key; combined keys come back as float32."""
    names = stored_keys(obs, key)
    if len(names) == 1:
        return np.asarray(obs[names[0]][index])
    return np.concatenate([np.asarray(obs[n][index], dtype=np.float32) for n in names], axis=-1)


class DemoDataset(Dataset):
    """Windows of one observation step (history 1) and a chunk of the next `chunk` actions.

    Item: {"actions": [chunk, A] float32, "action_mask": [chunk] (1 = real, 0 = padding past the
    episode end; padded steps repeat the last action), "obs": {key: tensor at t},
    "instruction": str, "goal_state"?: final state of the episode when goal_key is given}.
    """

    def __init__(self, path: str | Path, obs_keys: list[str], chunk: int = 10,
                 goal_key: str | None = None):
        self.path = str(path)
        if not Path(self.path).is_file():
            raise DatasetError(f"{self.path}: no such file")
        if chunk < 1:
            raise ValueError(f"chunk={chunk}: must be >= 1")
        self.obs_keys, self.chunk, self.goal_key = list(obs_keys), chunk, goal_key
        self._file: h5py.File | None = None
        self._pid = os.getpid()
        self.index: list[tuple[str, int]] = []
        self.lengths: dict[str, int] = {}
        self.instructions: dict[str, str] = {}
        try:
            with h5py.File(self.path, "r") as f:
                for name in demo_names(f):
                    g = f["data"][name]
                    if "actions" not in g:
                        raise DatasetError(f"{self.path}: {name} has no actions")
                    T = g["actions"].shape[0]
                    for key in self.obs_keys + ([goal_key] if goal_key else []):
                        stored = stored_keys(g["obs"], key) if "obs" in g else []
                        if not stored:
                            have = sorted(g["obs"]) if "obs" in g else []
                            raise DatasetError(f"{self.path}: {name} has no obs/{key}; it has {have}")
                        for n in stored:
                            if g["obs"][n].shape[0] != T:
                                raise DatasetError(f"{self.path}: {name}/obs/{n} length "
                                                   f"{g['obs'][n].shape[0]} != actions length {T}")
                    if T == 0:
                        continue
                    self.lengths[name] = T
                    self.instructions[name] = instruction_of(f, name)
                    self.index.extend((name, t) for t in range(T))
                first = f["data"][next(iter(self.lengths))] if self.lengths else None
                self.action_dim = first["actions"].shape[1] if first is not None else 0
                self.obs_shapes = {k: read_obs(first["obs"], k, 0).shape for k in self.obs_keys} \
                    if first is not None else {}
        except OSError as err:
            raise DatasetError(f"{self.path}: not a readable HDF5 file ({err})") from None
        if not self.index:
            raise DatasetError(f"{self.path}: the dataset is empty (no steps)")

    def __len__(self) -> int:
        return len(self.index)

    def _h5(self) -> h5py.File:
        # Per process: a forked DataLoader worker must not read through its parent's handle.
        if self._file is None or self._pid != os.getpid():
            self._file = h5py.File(self.path, "r")
            self._pid = os.getpid()
        return self._file

    def __getstate__(self) -> dict:
        return {**self.__dict__, "_file": None}

    def __getitem__(self, i: int) -> dict[str, Any]:
        name, t = self.index[i]
        g = self._h5()["data"][name]
        T = self.lengths[name]
        end = min(t + self.chunk, T)
        actions = np.asarray(g["actions"][t:end], dtype=np.float32)
        mask = np.zeros(self.chunk, dtype=np.float32)
        mask[: end - t] = 1.0
        if end - t < self.chunk:
            actions = np.concatenate([actions, np.repeat(actions[-1:], self.chunk - (end - t), 0)])
        if not np.isfinite(actions).all():
            raise DatasetError(f"{self.path}: {name} has NaN or inf actions near step {t}")
        item = {"actions": torch.from_numpy(actions), "action_mask": torch.from_numpy(mask),
                "obs": {k: torch.from_numpy(read_obs(g["obs"], k, t)) for k in self.obs_keys},
                "instruction": self.instructions[name]}
        if self.goal_key:
            item["goal_state"] = torch.from_numpy(
                read_obs(g["obs"], self.goal_key, T - 1).astype(np.float32))
        return item

    def iter_arrays(self, key: str) -> Iterable[np.ndarray]:
        """Stream one array per demo ("actions" or an obs key), for statistics."""
        f = self._h5()
        for name in self.lengths:
            g = f["data"][name]
            yield np.asarray(g["actions"] if key == "actions" else read_obs(g["obs"], key, ()),
                             dtype=np.float64)
