"""export_onnx: a MoDE model or a state-based MoDEPolicy as an ONNX folder that onnxruntime
samples without torch (mode.inference.onnx_export writes it; sample.py in it is the loop)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch

from ..data.normalize import MIN_RANGE
from ..inference.onnx_export import export_denoiser
from ..nn import MoDE
from .modeling import MoDEPolicy


def policy_description(policy: MoDEPolicy, tasks: list[str] | None) -> dict[str, Any]:
    """What the loop needs to encode an observation as the policy does: the state
    normalisation, the goal (instruction embeddings, computed here once by the policy's own
    encoder, or the goal-state rule) and the action un-normalisation."""
    cfg, stats = policy.config, policy.stats
    if cfg.cameras:
        raise ValueError(f"export_onnx: policies with cameras ({cfg.cameras}) are not exported: "
                         "their FiLM-ResNet encoders are not part of the graph. Export "
                         "policy.model and pass its conditioning (policy.encode(obs)) instead")
    if cfg.state_key is None:
        raise ValueError("export_onnx: the policy has no state observation to encode")
    if stats.is_mixture:
        raise ValueError("export_onnx: mixture policies (several datasets' statistics) are not "
                         "exported; export policy.model and pass its conditioning")
    # Either state normalisation is an affine map: the graph's loop applies (x - mean) / std.
    shift, scale = stats.state_affine(cfg.state_key, cfg.state_norm, cfg.state_min_scale)
    out: dict[str, Any] = {
        "state_key": cfg.state_key, "state_dim": cfg.state_dim, "goal": cfg.goal,
        "state_mean": shift.tolist(), "state_std": scale.tolist(),
        "action_lo": stats.action_min.tolist(),
        "action_range": (stats.action_max - stats.action_min).clamp_min(MIN_RANGE).tolist()}
    if cfg.goal == "task":
        tasks = list(cfg.task_vocab) if tasks is None else list(tasks)
        if not tasks:
            raise ValueError("export_onnx: name the instructions to export (tasks=[...]); the "
                             "policy's config lists none")
        with torch.no_grad():
            emb = policy.goal_embedding({"task": tasks}).float()
        out["task_embeddings"] = {t: e.tolist() for t, e in zip(tasks, emb)}
    return out


def export_onnx(model_or_policy: Any, path: str | Path, steps: int | None = None,
                schedule: str | None = None, sigma_min: float | None = None,
                sigma_max: float | None = None, tasks: list[str] | None = None) -> Path:
    """Write `path`/ with denoiser.onnx, mode_onnx.json and sample.py (see mode.onnx_sample).

    A MoDE model: its cached denoiser for the schedule (defaults: 10 steps, exponential,
    sigma in [1e-3, 80]); onnx_sample then takes its conditioning {"goal", "obs"}. A MoDEPolicy
    with a state observation and no cameras: its denoiser for the policy's own sampling
    settings, plus its normalisation and the embeddings of `tasks` (default: the config's
    task_vocab) so onnx_sample takes observations. Refuses what compile_cached refuses (token
    routing, the baselines) and policies with cameras, with the reason."""
    if isinstance(model_or_policy, MoDEPolicy):
        policy = model_or_policy
        cfg = policy.config
        return export_denoiser(policy.model, path, steps or cfg.steps, schedule or cfg.schedule,
                               cfg.sigma_min if sigma_min is None else sigma_min,
                               cfg.sigma_max if sigma_max is None else sigma_max,
                               policy=policy_description(policy, tasks))
    if not isinstance(model_or_policy, MoDE):
        raise ValueError(f"export_onnx: expected a MoDE model or a MoDEPolicy, got "
                         f"{type(model_or_policy).__name__}")
    if tasks is not None:
        raise ValueError("export_onnx: tasks= applies to policies (a model takes its "
                         "conditioning directly)")
    return export_denoiser(model_or_policy, path, steps or 10, schedule or "exponential",
                           1e-3 if sigma_min is None else sigma_min,
                           80.0 if sigma_max is None else sigma_max)
