"""A mode policy written in LeRobot's pretrained-model layout, for lerobot-eval and LeRobot's hub
tools (the lerobot_policy_mode plugin loads it as policy type "mode"); no LeRobot needed here.

The folder holds what LeRobot's PreTrainedPolicy.save_pretrained writes:
  config.json                 the plugin's ModeConfig: "type": "mode", input / output features,
                              the sampling settings, and mode's PolicyConfig in "mode_config_json"
  model.safetensors           the plugin module's state: "mode.<name>" the policy's weights,
                              "norm.<name>" its normalisation statistics ("." written "__")
  policy_preprocessor.json    rename, add the batch dimension, move to the device
  policy_postprocessor.json   move actions to the CPU
mode.MoDEPolicy.from_pretrained reads such a folder back (mode.policy.checkpoint).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from ..data.lerobot_v3 import feature_name
from ..utils.atomic import atomic_write
from .checkpoint import lerobot_stat_names


def lerobot_config(config: Any, device: str = "cpu") -> dict[str, Any]:
    """The ModeConfig fields that describe `config` (the others keep the plugin's defaults)."""
    inputs: dict[str, Any] = {}
    if config.state_key:
        inputs["observation.state"] = {"type": "STATE", "shape": [config.state_dim]}
    for cam in config.cameras:
        inputs[feature_name(f"{cam}_image")] = {"type": "VISUAL",
                                                "shape": [3, config.image_size, config.image_size]}
    return {"type": "mode", "n_obs_steps": 1, "input_features": inputs,
            "output_features": {"action": {"type": "ACTION", "shape": [config.action_dim]}},
            "device": device, "chunk_size": config.model.action_horizon,
            "n_action_steps": config.n_action_steps,
            "replan_on_switch": list(config.replan_on_switch),
            "replan_switch_age": config.replan_switch_age, "goal_encoder": config.goal_encoder,
            "task_dim": config.task_dim, "image_size": config.image_size,
            "state_norm": config.state_norm, "num_inference_steps": config.steps,
            "task_vocab": list(config.task_names or config.task_vocab),
            "mode_config_json": json.dumps(config.to_dict())}


def processors(device: str) -> tuple[dict, dict]:
    pre = {"name": "policy_preprocessor", "steps": [
        {"registry_name": "rename_observations_processor", "config": {"rename_map": {}}},
        {"registry_name": "to_batch_processor", "config": {}},
        {"registry_name": "device_processor", "config": {"device": device, "float_dtype": None}}]}
    post = {"name": "policy_postprocessor", "steps": [
        {"registry_name": "device_processor", "config": {"device": "cpu", "float_dtype": None}}]}
    return pre, post


def save_lerobot_layout(policy: Any, directory: str | Path, device: str = "cpu",
                        state_dict: dict | None = None) -> Path:
    """Write `policy` (a MoDEPolicy) as a LeRobot pretrained-model folder; each file atomically.
    `state_dict` overrides the weights written (e.g. the EMA weights)."""
    from safetensors.torch import save_file
    if policy.config.goal != "task":
        raise ValueError("save_lerobot_layout: LeRobot's datasets and envs give a task string, "
                         "not a goal state; only instruction-conditioned policies are exported")
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    weights = {f"mode.{k}": v.detach().cpu().contiguous()
               for k, v in (state_dict or policy.state_dict()).items()}
    for name, t in lerobot_stat_names(policy.stats).items():
        weights[f"norm.{name}"] = t.cpu().contiguous()
    atomic_write(directory / "model.safetensors",
                 lambda p: save_file(weights, str(p), metadata={"format": "pt"}))
    pre, post = processors(device)
    for name, body in (("config.json", lerobot_config(policy.config, device)),
                       ("policy_preprocessor.json", pre), ("policy_postprocessor.json", post)):
        atomic_write(directory / name, lambda p, b=body: p.write_text(json.dumps(b, indent=4)))
    return directory
