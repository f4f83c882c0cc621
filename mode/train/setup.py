"""Run setup: override routing, datasets, normalisation statistics and the policy of a run."""

from __future__ import annotations

import json
import os
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any

import torch

from ..data import DemoDataset, NormStats, open_dataset
from ..data.mixture import MixtureDataset
from ..nn import count_parameters
from ..nn.registry import architecture_of, config_from_dict
from ..nn.registry import preset as denoiser_preset
from ..policy import MoDEPolicy, PolicyConfig
from ..utils.atomic import atomic_write
from .config import TrainConfig
from .device import resolve_device


@dataclass
class PreparedRun:
    policy: MoDEPolicy
    dataset: DemoDataset
    train_config: TrainConfig
    resolved: dict[str, Any]


def data_specs(data: "str | Path | list") -> list[tuple[Any, float]]:
    """(path, weight) pairs of one path or a mixture list."""
    return [(d, 1.0) if not isinstance(d, (tuple, list)) else (d[0], float(d[1]))
            for d in (data if isinstance(data, list) else [data])]


def route_overrides(overrides: dict[str, Any], architecture: str, preset: str,
                    fine_tuning: bool) -> dict[str, dict[str, Any]]:
    """{"train", "policy", "model"} -> {field: value}. A plain key goes to the first config
    that has it, in the order TrainConfig, PolicyConfig, denoiser config: "steps" is the number
    of optimizer steps, "policy.steps" the number of DDIM sampling steps. "train.", "policy."
    and "model." prefixes route explicitly. An unknown name raises."""
    train_keys = {f.name for f in fields(TrainConfig)}
    policy_keys = {f.name for f in fields(PolicyConfig)} - {"model", "state_dim", "action_dim"}
    model_keys = {f.name for f in fields(denoiser_preset(architecture, preset))} - {"architecture"}
    groups = {"train": train_keys, "policy": set() if fine_tuning else policy_keys,
              "model": set() if fine_tuning else model_keys}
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
            if fine_tuning else ""))
    return routed


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, (int, float)) and isinstance(b, (int, float)) and \
            not isinstance(a, bool) and not isinstance(b, bool):
        return float(a) == float(b)
    return a == b


def resume_settings(out: str | Path, data: list, overrides: dict[str, Any],
                    given: dict[str, Any], allow_changes: bool = False
                    ) -> dict[str, Any] | None:
    """The prepare_run arguments that restore a run from its <out>/resolved_config.json (plus
    "changed", the fields --change-config changes, and "saved_policy", the policy config the
    rebuilt run must equal), or None when <out> holds no run yet. `given`: the run settings the command line set
    explicitly (preset, architecture, state_key, cameras, goal, chunk, init_from, member);
    `overrides`: its key=value pairs. Anything given that differs from the saved run is a
    ValueError naming the fields; with `allow_changes`, TrainConfig fields may change (steps,
    lr, ...), never the policy's."""
    path = Path(out) / "resolved_config.json"
    if not path.is_file():
        return None
    saved = json.loads(path.read_text())
    policy, model = saved["policy"], saved["policy"]["model"]
    architecture = architecture_of(config_from_dict(model))
    preset = saved.get("preset", given.get("preset") or "small")
    current = {"preset": preset, "architecture": architecture,
               "state_key": policy["state_key"], "cameras": policy["cameras"],
               "goal": policy["goal"], "chunk": model["action_horizon"],
               "init_from": saved["init_from"], "member": saved["member"]}
    conflicts, allowed = [], []
    for key, value in given.items():
        if value is not None and key in current and not _same(value, current[key]):
            conflicts.append(f"{key} (saved {current[key]!r}, command line {value!r})")
    specs = [{"path": str(p), "weight": w} for p, w in data_specs(data)]
    if specs != saved["data"]:
        conflicts.append(f"data (saved {saved['data']}, command line {specs})")
    fine_tuning = saved["init_from"] is not None
    for group, values in route_overrides(overrides, architecture, preset, fine_tuning).items():
        have = {"train": saved["train"], "policy": policy, "model": model}[group]
        for name, value in values.items():
            if _same(value, have.get(name)):
                continue
            text = f"{group}.{name} (saved {have.get(name)!r}, command line {value!r})"
            if group == "train" and allow_changes:
                allowed.append(text)
                saved["train"][name] = value
            else:
                conflicts.append(text)
    if conflicts:
        hint = "" if allow_changes else (" (--change-config lets TrainConfig fields change; "
                                         "the policy's never can)")
        raise ValueError(f"--resume: the command line disagrees with the saved run in {out}: "
                         f"{'; '.join(conflicts)}{hint}")
    restored = {f"train.{k}": v for k, v in saved["train"].items()}
    if not fine_tuning:
        keep = {f.name for f in fields(PolicyConfig)} - {
            "model", "state_dim", "action_dim", "format_version",
            "state_key", "cameras", "goal"}              # the last three: run settings below
        restored.update({f"policy.{k}": v for k, v in policy.items() if k in keep})
        # Sizes that come from the data and the run settings are derived again, not set.
        derived = {"architecture", "action_dim", "action_horizon", "goal_dim", "obs_dim",
                   "n_obs_tokens"}
        restored.update({f"model.{k}": v for k, v in model.items() if k not in derived})
    return {**{k: current[k] for k in ("preset", "state_key", "cameras", "goal", "chunk",
                                       "architecture", "init_from", "member")},
            "overrides": restored, "changed": allowed, "saved_policy": policy}


def prepare_run(data: "str | Path | list", out: str | Path, preset: str = "small",
                state_key: str | None = "state", cameras: list[str] | None = None,
                goal: str = "task", chunk: int = 10, overrides: dict[str, Any] | None = None,
                architecture: str = "mode", init_from: str | Path | None = None,
                member: int | None = None) -> PreparedRun:
    """Dataset, normalisation statistics, policy and TrainConfig for a run directory.

    `data`: one HDF5 file or LeRobotDataset v3 folder (mode.data.open_dataset), or a list of
    them / (path, weight) pairs for a dataset mixture
    (per-member statistics, padded sizes, sampling by weight; see mode.data.mixture).
    `init_from`: a saved policy to start from (fine-tuning) instead of a new one; its config and
    normalisation statistics are kept, and for a mixture policy `member` names the member the
    data trains as. `overrides` maps field names of TrainConfig, PolicyConfig or the
    architecture's denoiser config (MoDEConfig, DPCNNConfig, DPTConfig) to values; an unknown
    name raises. The resolved configuration is written to <out>/resolved_config.json."""
    cameras = list(cameras or [])
    state_key = state_key or None
    specs = data_specs(data)
    routed = route_overrides(overrides or {}, architecture, preset, init_from is not None)
    train_cfg = TrainConfig(**routed["train"])
    resolve_device(train_cfg.device)           # a device that is not here: before any work
    torch.manual_seed(train_cfg.seed)          # the same seed gives the same initial weights
    if init_from is not None:
        policy = MoDEPolicy.from_pretrained(init_from)
        config, stats = policy.config, policy.stats
        obs_keys = ([config.state_key] if config.state_key else []) + \
            [f"{c}_image" for c in config.cameras]
        members = [open_dataset(p, obs_keys, chunk=config.model.action_horizon,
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
        members = [open_dataset(p, obs_keys, chunk=chunk,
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
        if hasattr(dataset, "tasks"):             # a LeRobot v3 dataset: its task_index order
            policy_fields.setdefault("task_names", list(dataset.tasks))
        state_dim = dataset.obs_shapes[state_key][0] if state_key else 0
        config = PolicyConfig.create(
            preset, state_dim=state_dim, action_dim=dataset.action_dim, chunk=chunk,
            state_key=state_key, cameras=cameras, goal=goal, architecture=architecture,
            model_overrides=routed["model"],
            **policy_fields)
        policy = MoDEPolicy(config, stats)
    resolved = {"preset": preset, "policy": config.to_dict(), "train": asdict(train_cfg),
                "data": [{"path": str(p), "weight": w} for p, w in specs],
                "init_from": None if init_from is None else str(init_from), "member": member,
                "windows": len(dataset), "parameters": count_parameters(policy.model)}
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    if int(os.environ.get("RANK", "0")) == 0:          # one writer under torchrun
        atomic_write(out / "resolved_config.json",
                     lambda p: p.write_text(json.dumps(resolved, indent=2) + "\n"))
    return PreparedRun(policy, dataset, train_cfg, resolved)
