"""Run setup: override routing, datasets, normalisation statistics and the policy of a run."""

from __future__ import annotations

import json
import os
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any

import torch

from ..data import DemoDataset, NormStats
from ..data.mixture import MixtureDataset
from ..nn import count_parameters
from ..nn.registry import preset as denoiser_preset
from ..policy import MoDEPolicy, PolicyConfig
from ..utils.atomic import atomic_write
from .config import TrainConfig


@dataclass
class PreparedRun:
    policy: MoDEPolicy
    dataset: DemoDataset
    train_config: TrainConfig
    resolved: dict[str, Any]


def prepare_run(data: "str | Path | list", out: str | Path, preset: str = "small",
                state_key: str | None = "state", cameras: list[str] | None = None,
                goal: str = "task", chunk: int = 10, overrides: dict[str, Any] | None = None,
                architecture: str = "mode", init_from: str | Path | None = None,
                member: int | None = None) -> PreparedRun:
    """Dataset, normalisation statistics, policy and TrainConfig for a run directory.

    `data`: one HDF5 path, or a list of paths / (path, weight) pairs for a dataset mixture
    (per-member statistics, padded sizes, sampling by weight; see mode.data.mixture).
    `init_from`: a saved policy to start from (fine-tuning) instead of a new one; its config and
    normalisation statistics are kept, and for a mixture policy `member` names the member the
    data trains as. `overrides` maps field names of TrainConfig, PolicyConfig or the
    architecture's denoiser config (MoDEConfig, DPCNNConfig, DPTConfig) to values; an unknown
    name raises. The resolved configuration is written to <out>/resolved_config.json."""
    overrides = dict(overrides or {})
    cameras = list(cameras or [])
    state_key = state_key or None
    specs = [(d, 1.0) if not isinstance(d, (tuple, list)) else (d[0], float(d[1]))
             for d in (data if isinstance(data, list) else [data])]
    train_keys = {f.name for f in fields(TrainConfig)}
    policy_keys = {f.name for f in fields(PolicyConfig)} - {"model", "state_dim", "action_dim"}
    model_keys = {f.name for f in fields(denoiser_preset(architecture, preset))} - {"architecture"}
    # A plain key goes to the first config that has it, in the order TrainConfig, PolicyConfig,
    # denoiser config: "steps" is the number of optimizer steps, "policy.steps" the number of
    # DDIM sampling steps. "train.", "policy." and "model." prefixes route explicitly.
    groups = {"train": train_keys, "policy": set() if init_from is not None else policy_keys,
              "model": set() if init_from is not None else model_keys}
    routed: dict[str, dict[str, Any]] = {"train": {}, "policy": {}, "model": {}}
    unknown = []
    for key, value in overrides.items():
        prefix, dot, name = key.partition(".")
        if dot and prefix in groups:
            target = prefix if name in groups[prefix] else None
        else:
            name = key
            target = next((g for g, keys in groups.items() if key in keys), None)
        if target is None:
            unknown.append(key)
        else:
            routed[target][name] = value
    if unknown:
        raise ValueError(f"unknown override(s) {sorted(unknown)}" + (
            " (a fine-tuning run keeps the saved policy's config; only TrainConfig fields)"
            if init_from is not None else ""))
    train_cfg = TrainConfig(**routed["train"])
    torch.manual_seed(train_cfg.seed)          # the same seed gives the same initial weights
    if init_from is not None:
        policy = MoDEPolicy.from_pretrained(init_from)
        config, stats = policy.config, policy.stats
        obs_keys = ([config.state_key] if config.state_key else []) + \
            [f"{c}_image" for c in config.cameras]
        members = [DemoDataset(p, obs_keys, chunk=config.model.action_horizon,
                               goal_key=config.state_key if config.goal == "state" else None)
                   for p, _ in specs]
        if stats.is_mixture:
            if member is None or len(members) != 1:
                raise ValueError(f"{init_from} was trained on a mixture of {stats.n_members} "
                                 "datasets: fine-tune on one --data with --member K")
            pad = {"actions": config.action_dim}
            if config.state_key:
                pad[config.state_key] = config.state_dim
            dataset = MixtureDataset(members, ids=[member], pad_to=pad)
        elif len(members) == 1:
            dataset = members[0]
        else:
            raise ValueError(f"{init_from} was trained on one dataset; fine-tune it on one")
        policy.train()
    else:
        obs_keys = ([state_key] if state_key else []) + [f"{c}_image" for c in cameras]
        members = [DemoDataset(p, obs_keys, chunk=chunk,
                               goal_key=state_key if goal == "state" else None)
                   for p, _ in specs]
        if len(members) == 1:
            dataset = members[0]
            stats = NormStats.compute(dataset, [state_key] if state_key else [])
        else:
            dataset = MixtureDataset(members, [w for _, w in specs])
            stats = dataset.stats([state_key] if state_key else [])
        policy_fields = dict(routed["policy"])
        policy_fields.setdefault("task_vocab", sorted(set(dataset.instructions.values())))
        state_dim = dataset.obs_shapes[state_key][0] if state_key else 0
        config = PolicyConfig.create(
            preset, state_dim=state_dim, action_dim=dataset.action_dim, chunk=chunk,
            state_key=state_key, cameras=cameras, goal=goal, architecture=architecture,
            model_overrides=routed["model"],
            **policy_fields)
        policy = MoDEPolicy(config, stats)
    resolved = {"policy": config.to_dict(), "train": asdict(train_cfg),
                "data": [{"path": str(p), "weight": w} for p, w in specs],
                "init_from": None if init_from is None else str(init_from), "member": member,
                "windows": len(dataset), "parameters": count_parameters(policy.model)}
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    if int(os.environ.get("RANK", "0")) == 0:          # one writer under torchrun
        atomic_write(out / "resolved_config.json",
                     lambda p: p.write_text(json.dumps(resolved, indent=2) + "\n"))
    return PreparedRun(policy, dataset, train_cfg, resolved)
