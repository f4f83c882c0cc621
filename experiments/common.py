"""What the experiment scripts share: the runs and setups of the comparisons, their labels and
checks. A library only: the scripts beside it (compare, report, curves, ...) import it; it
imports none of them.
"""

from __future__ import annotations

import json
import subprocess
from pathlib import Path
from typing import NamedTuple

import torch

import mode
from mode.envs.collect import collect_metaworld
from mode.envs.metaworld import MT10
from mode.eval import evaluate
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
    # Real-time chunking trained with clean prefixes of up to 4 actions (issue 31's "trained"
    # runner in async_eval.py delay).
    "mode_rtc": ("mode", {**MODEL, "rtc_prefix_steps": 4}),
    "no_noise_token": ("mode", {**MODEL, "noise_conditioning": "attention"}),
    "no_noise_attention": ("mode", {**MODEL, "noise_conditioning": "token"}),
    "dp_t": ("dp-t", {"embed_dim": 128, "n_layers": 4, "n_heads": 4, "dropout": 0.0}),
    "dp_cnn": ("dp-cnn", {"down_dims": [64, 128, 256]}),
}


class Setup(NamedTuple):
    """Where a comparison runs: its tasks, the policy's observations and its simulator."""
    tasks: str | list[str]          # Meta-World: "mt10" | "mt50" | names; LIBERO: "all"
    cameras: list[str]
    state_key: str | None           # the state observation the policy reads (None: images only)
    benchmark: str = "metaworld"    # "metaworld" or a LIBERO suite (mode.envs.libero)


SETUPS: dict[str, Setup] = {
    "mt10": Setup("mt10", [], "state"),
    "mt50": Setup("mt50", [], "state"),
    # Tasks whose goal is visible in the scene (a drawer, a door, a button); reach and push
    # place an invisible goal that only the state reveals.
    "images": Setup([t for t in MT10 if t.startswith(("drawer-open", "door-open", "button-press"))],
                    ["corner", "gripperPOV"], None),
    # LIBERO-Object from the scripted experts' demonstrations (fresh layouts), evaluated on the
    # official initial states. The target object is named only by the instruction, so the
    # policy sees every object's pose (object_states) beside the end effector and gripper.
    "libero_object": Setup("all", [], "ee_states+gripper_states+object_states", "libero_object"),
}


def collect_setup(setup: str, demos: int, data: Path, workers: int,
                  action_noise: float = 0.0, descent_noise: float = 0.0,
                  rotation_noise: bool = False, expert_revision: int | None = None) -> None:
    """The setup's scripted-expert demonstrations, `demos` per task, into `data`
    (action_noise / descent_noise > 0, rotation_noise: LIBERO's perturbed execution,
    mode.envs.libero_collect, with twice the attempts: under noise the expert kept as few as
    0.36 of its cream cheese attempts (rotation noise; 0.86 under position and descent noise),
    and 3 per demonstration would leave some missing); expert_revision: the LIBERO expert's
    revision (mode.envs.libero_expert.REVISIONS; None: its default, REVISION)."""
    s = SETUPS[setup]
    if s.benchmark == "metaworld":
        if action_noise or descent_noise or rotation_noise or expert_revision is not None:
            raise ValueError(f"action_noise={action_noise}, descent_noise={descent_noise}, "
                             f"rotation_noise={rotation_noise}, expert_revision={expert_revision}: "
                             f"only LIBERO collection has these settings, and {setup} is a "
                             "Meta-World setup")
        collect_metaworld(s.tasks, demos, data, cameras=s.cameras, workers=workers)
    else:
        from mode.envs.libero_collect import collect_libero
        perturbed = bool(action_noise or descent_noise)
        collect_libero(s.benchmark, demos, data, cameras=s.cameras, workers=workers,
                       action_noise=action_noise, descent_noise=descent_noise,
                       rotation_noise=rotation_noise, max_attempts=6 if perturbed else 3,
                       expert_revision=expert_revision)


def evaluate_setup(setup: str, policy: Path, tasks: str | list[str], episodes: int, seed: int,
                   out: Path, workers: int, compiled: bool,
                   asynchronous: dict | None = None, precision: str = "float32",
                   settings: dict | None = None) -> dict:
    """eval_info of a saved policy on the setup's simulator: `episodes` per task on evaluation
    seed `seed` (Meta-World: held-out layouts; LIBERO: the first `episodes` official initial
    states, which every seed shares), through an AsyncPolicy with `asynchronous` if given;
    `precision`: compile_cached's weights and compute ("auto": its precision="auto");
    `settings`: other values of the policy's inference settings (load time, the weights as
    saved; mode.policy.config.INFERENCE_SETTINGS)."""
    s = SETUPS[setup]
    how = {"weights": precision, "compute": precision}
    if tasks == "all":                    # every task of the setup (a LIBERO suite's, MT10's)
        tasks = s.tasks
    if s.benchmark == "metaworld":
        return evaluate(policy, tasks, episodes, seeds=[seed], out=out, workers=workers,
                        compiled=compiled, progress=False, asynchronous=asynchronous,
                        settings=settings, **how)
    from mode.envs.libero import suite_tasks
    from mode.eval.libero import evaluate_libero
    names = suite_tasks(s.benchmark)
    indices = None if tasks == "all" else [names.index(t) for t in tasks]
    return evaluate_libero(policy, s.benchmark, episodes, seeds=[seed], out=out, workers=workers,
                           compiled=compiled, task_indices=indices, progress=False,
                           asynchronous=asynchronous, settings=settings, **how)


def setup_dir(setup: str, out: str | None) -> Path:
    """Where a setup's runs live: experiments/runs for mt10 (the first setup, kept where its runs
    were written), experiments/runs/<setup> for the others."""
    runs = Path(__file__).parent / "runs"
    return Path(out) if out else runs if setup == "mt10" else runs / setup


def run_setup(run: Path) -> str:
    """A run directory's setup: from its summary once it has one, else from where it lies
    (runs/<setup>/<run>, the mt10 runs at the top of runs/: setup_dir)."""
    summary = run / "result.json"
    if summary.is_file():
        return json.loads(summary.read_text())["setup"]
    return run.parent.name if run.parent.name in SETUPS else "mt10"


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


def classes_of(task: dict) -> dict | None:
    """One task's episodes per outcome class of an eval_info's per_task entry (LIBERO
    pick-and-place: mode.envs.libero_outcome; None where the task cannot tell), with
    "never_closed" (its failed episodes that never commanded the gripper closed) where the
    evaluation counted closes."""
    classes = task.get("outcomes")
    if classes is None or task.get("never_closed") is None:
        return classes
    return {**classes, "never_closed": task["never_closed"]}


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


def prepare(name: str, setup: str, data: Path, run_dir: Path, train: dict,
            state_key: str | None = None):
    """The policy, dataset and training config of run `name` in `setup` (mode.train.prepare_run
    with the run's architecture and overrides, the setup's observations, or `state_key` instead
    of its state, and the MiniLM goal unless `train` names another goal_encoder)."""
    arch, overrides = RUNS[name]
    s = SETUPS[setup]
    return prepare_run(data, run_dir, preset="small", architecture=arch, cameras=s.cameras,
                       state_key=state_key or s.state_key,
                       overrides={"goal_encoder": "minilm", **overrides, **train})


def label(record: dict) -> str:
    """The run's row: its name, with the steps when they differ from the comparisons' default
    (run_label; the first runs were written before there were labels)."""
    return record.get("label", record["run"])
