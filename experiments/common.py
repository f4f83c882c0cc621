"""What the experiment scripts share: the runs and setups of the comparisons, their labels and
checks. A library only: the scripts beside it (compare, report, curves, ...) import it; it
imports none of them.
"""

from __future__ import annotations

import subprocess
from pathlib import Path

import torch

import mode
from mode.envs.metaworld import MT10
from mode.train import prepare_run

MODEL = {"embed_dim": 128, "n_layers": 4, "n_heads": 4, "attn_dropout": 0.0,
         "resid_dropout": 0.0, "mlp_dropout": 0.0}
RUNS: dict[str, tuple[str, dict]] = {
    # name: (architecture, denoiser overrides)
    "mode": ("mode", MODEL),
    "dense_active": ("mode", {**MODEL, "n_experts": 1, "top_k": 1, "mlp_ratio": 8}),
    "dense_total": ("mode", {**MODEL, "n_experts": 1, "top_k": 1, "mlp_ratio": 16}),
    "token_routing": ("mode", {**MODEL, "routing": "token"}),
    # Noise routing, but training draws an expert set per token rather than per sample (the
    # authors' code): the alternative the 1500-step analysis needed.
    "token_sampling": ("mode", {**MODEL, "router_sampling": "token"}),
    "top1": ("mode", {**MODEL, "top_k": 1}),
    "shared_expert": ("mode", {**MODEL, "shared_expert": True}),
    "lb_0.1": ("mode", {**MODEL, "lb_weight": 0.1}),
    "lb_0.001": ("mode", {**MODEL, "lb_weight": 0.001}),
    "film": ("mode", {**MODEL, "noise_conditioning": "film"}),
    "no_noise_token": ("mode", {**MODEL, "noise_conditioning": "attention"}),
    "no_noise_attention": ("mode", {**MODEL, "noise_conditioning": "token"}),
    "dp_t": ("dp-t", {"embed_dim": 128, "n_layers": 4, "n_heads": 4, "dropout": 0.0}),
    "dp_cnn": ("dp-cnn", {"down_dims": [64, 128, 256]}),
}


# setup: (tasks, cameras, state observations)
SETUPS: dict[str, tuple[str | list[str], list[str], bool]] = {
    "mt10": ("mt10", [], True),
    "mt50": ("mt50", [], True),
    # Tasks whose goal is visible in the scene (a drawer, a door, a button); reach and push
    # place an invisible goal that only the state reveals.
    "images": ([t for t in MT10 if t.startswith(("drawer-open", "door-open", "button-press"))],
               ["corner", "gripperPOV"], False),
}


DEFAULT_STEPS = 1500


def run_label(name: str, steps: int) -> str:
    """A run's name in tables and directories: `name`, or `name_<steps>steps` for a run trained
    longer or shorter than the comparisons' DEFAULT_STEPS (a separate run, not a continuation:
    the learning-rate schedule scales with the steps)."""
    return name if steps == DEFAULT_STEPS else f"{name}_{steps}steps"


def cacheable(arch: str, overrides: dict) -> bool:
    """Whether compile_cached accepts a run's model (noise routing; dense twins included)."""
    return arch == "mode" and overrides.get("routing", "noise") == "noise"


def git_commit() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True,
                              cwd=Path(__file__).parent).stdout.strip()
    except OSError:
        return "unknown"


def check_episodes(info: dict, what: str) -> None:
    """Refuse an evaluation in which an episode raised: a crashed episode is not a failed one,
    and a success rate that counted it would mean nothing."""
    errors = [e["error"] for e in info["episodes"] if e["error"]]
    if errors:
        raise RuntimeError(f"{what}: {len(errors)} episode(s) raised; the first:\n{errors[0]}")


def forward_flops(policy: mode.MoDEPolicy) -> int:
    from torch.utils.flop_counter import FlopCounterMode
    cfg = policy.config.model
    # The denoiser's FLOPs; image encoders run once per replan, not per denoising step.
    cond = {"goal": torch.zeros(1, cfg.goal_dim), "obs": torch.zeros(1, cfg.n_obs_tokens,
                                                                    cfg.obs_dim)}
    x = torch.zeros(1, cfg.action_horizon, cfg.action_dim)
    with torch.inference_mode(), FlopCounterMode(display=False) as counter:
        policy.edm.denoise(policy.model.eval(), x, torch.full((1,), 1.0), cond)
    return counter.get_total_flops()


def prepare(name: str, setup: str, data: Path, run_dir: Path, train: dict):
    """The policy, dataset and training config of run `name` in `setup` (mode.train.prepare_run
    with the run's architecture and overrides, the setup's observations and the MiniLM goal)."""
    arch, overrides = RUNS[name]
    _, cameras, state = SETUPS[setup]
    return prepare_run(data, run_dir, preset="small", architecture=arch, cameras=cameras,
                       state_key="state" if state else None,
                       overrides={**overrides, **train, "goal_encoder": "minilm"})


def label(record: dict) -> str:
    """The run's row: its name, with the steps when they differ from the comparisons' default
    (run_label; the first runs were written before there were labels)."""
    return record.get("label", record["run"])
