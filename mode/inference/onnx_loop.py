"""The reference sampling loop of a MoDE exported by mode.export_onnx: numpy and onnxruntime only.

This file is self-contained (no torch, no mode): export_onnx copies it into the export folder as
sample.py, so a robot computer needs only that folder, numpy and onnxruntime:

    from sample import onnx_sample
    actions = onnx_sample("exported/", {"observation.state": state, "task": "open the door"},
                          noise)                      # noise: standard normal [B, chunk, A]

cond is the model's conditioning {"goal" [B, goal_dim], "obs" [B, n_obs, obs_dim]} (actions
come back in the model's units), or, for an exported policy, an observation
{"observation.state" [B, state_dim], "task" (instruction strings) or "observation.goal"} (actions
come back in the environment's units). Unbatched observations give unbatched actions. NaN or
inf in any input is a ValueError naming the key; non-finite actions are a FloatingPointError.
"""

from __future__ import annotations

import json
import os
from typing import Any

import numpy as np

_LOADED: dict[str, tuple[dict, Any]] = {}


def load(folder: str, threads: int | None = None) -> tuple[dict, Any]:
    """(mode_onnx.json, onnxruntime session) of an export folder, loaded once per export (a
    new export into the same folder is a new file, and is loaded again); `threads`:
    onnxruntime's intra-op threads (default: its own choice, the physical cores)."""
    folder = os.path.abspath(folder)
    path = os.path.join(folder, "mode_onnx.json")
    try:
        st = os.stat(path)
    except OSError:
        raise ValueError(f"{folder}: no mode_onnx.json (not a mode.export_onnx folder)") from None
    key = f"{folder}:{st.st_ino}:{st.st_mtime_ns}:{threads}"
    if key not in _LOADED:
        import onnxruntime as ort
        with open(path) as f:
            meta = json.load(f)
        if meta.get("format") != "mode-onnx/1":
            raise ValueError(f"{folder}: not a mode ONNX export (format {meta.get('format')!r})")
        options = ort.SessionOptions()
        if threads is not None:
            options.intra_op_num_threads = threads
        session = ort.InferenceSession(os.path.join(folder, meta["graph"]), options,
                                       providers=["CPUExecutionProvider"])
        _LOADED.clear()                  # one export at a time: a re-export frees the old one
        _LOADED[key] = (meta, session)
    return _LOADED[key]


def _array(cond: dict, key: str, rank: int) -> tuple[np.ndarray, bool]:
    """A float32 array with a batch dimension, whether it came batched; NaN / inf refused."""
    x = np.asarray(cond[key], dtype=np.float32)
    batched = x.ndim == rank + 1
    x = x if batched else x[None]
    if x.ndim != rank + 1:
        raise ValueError(f"{key}: expected {rank} or {rank + 1} dimensions, got {x.ndim}")
    bad = ~np.isfinite(x.reshape(len(x), -1)).all(axis=1)
    if bad.any():
        raise ValueError(f"{key}: contains NaN or inf at batch index {np.flatnonzero(bad)[:5].tolist()}")
    return x, batched


def encode(meta: dict, cond: dict) -> tuple[np.ndarray, np.ndarray | None, bool]:
    """(goal, obs, batched) for the graph: the model's conditioning as given, or a policy
    observation normalised as the policy does it."""
    if "goal" in cond:
        goal, batched = _array(cond, "goal", 1)
        obs = _array(cond, "obs", 2)[0] if meta["n_obs_tokens"] else None
        return goal, obs, batched
    policy = meta.get("policy")
    if policy is None:
        raise ValueError(f"cond: expected keys 'goal' and 'obs' (a model export), got {sorted(cond)}")
    state, batched = _array(cond, "observation.state", 1)
    mean, std = np.float32(policy["state_mean"]), np.float32(policy["state_std"])
    if policy["goal"] == "state":
        goal = (_array(cond, "observation.goal", 1)[0] - mean) / std
    else:
        tasks = [cond["task"]] if isinstance(cond["task"], str) else list(cond["task"])
        missing = [t for t in tasks if t not in policy["task_embeddings"]]
        if missing:
            raise ValueError(f"task {missing[0]!r}: not among the {len(policy['task_embeddings'])} "
                             "instructions exported (export_onnx(..., tasks=[...]))")
        goal = np.float32([policy["task_embeddings"][t] for t in tasks])
    return goal, ((state - mean) / std)[:, None, :], batched


def onnx_sample(folder: str, cond: dict, noise: Any, threads: int | None = None) -> np.ndarray:
    """DDIM over the exported schedule: x = noise * sigma_0, then x <- (s'/s) x + (1 - s'/s) D(x)."""
    meta, session = load(folder, threads)
    goal, obs, batched = encode(meta, cond)
    noise = np.asarray(noise, dtype=np.float32)
    noise = noise if noise.ndim == 3 else noise[None]
    if noise.shape != (len(goal), meta["action_horizon"], meta["action_dim"]) or \
            not np.isfinite(noise).all():
        raise ValueError(f"noise: expected finite [{len(goal)}, {meta['action_horizon']}, "
                         f"{meta['action_dim']}], got {list(noise.shape)}")
    sigmas = meta["sigmas"]
    feeds = {"goal": goal} if obs is None else {"goal": goal, "obs": obs}
    x = noise * np.float32(sigmas[0])
    for i in range(len(sigmas) - 1):
        d = session.run(["denoised"], {**feeds, "x": x, "step": np.array(i, np.int64)})[0]
        r = sigmas[i + 1] / sigmas[i]
        x = d if sigmas[i + 1] == 0 else np.float32(r) * x + np.float32(1 - r) * d
    bad = ~np.isfinite(x.reshape(len(x), -1)).all(axis=1)
    if bad.any():
        raise FloatingPointError(f"sampling produced NaN or inf actions at batch index "
                                 f"{np.flatnonzero(bad)[:5].tolist()}; refusing to return them")
    if "goal" not in cond:
        x = (x + 1) / 2 * np.float32(meta["policy"]["action_range"]) + \
            np.float32(meta["policy"]["action_lo"])
    return x if batched else x[0]
