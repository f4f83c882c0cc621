"""Training a MoDEPolicy on demonstrations: AdamW, warm-up/hold/cosine schedule, EMA, atomic
checkpoints and exact resume.

Checkpoints live in <out>/checkpoints/step_<n>/ (policy weights, EMA weights, normalisation,
config as safetensors/JSON; optimizer, RNG and data-order state in train_state.pt, read back with
torch.load(weights_only=True)). A checkpoint is written into step_<n>.tmp/ and renamed, then the
`latest` pointer file is replaced atomically, so an interrupted write leaves the previous
checkpoint in force. `resume=True` continues exactly where the latest checkpoint stopped: same
data order, same noise draws, same dropout masks.
"""

from __future__ import annotations

import copy
import json
import math
import os
import shutil
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Callable, Iterator

import torch
from torch import nn

from .atomic import atomic_write
from .config import check_finite_numbers, check_ints
from .data import DemoDataset
from .data.mixture import MixtureDataset
from .distributed import DataParallel
from .draws import BatchDraws
from .policy import MoDEPolicy, collate


@dataclass
class TrainConfig:
    steps: int = 2000
    batch_size: int = 64
    lr: float = 1e-4
    beta1: float = 0.9
    beta2: float = 0.95
    weight_decay: float = 0.05
    """Applied to matrices and conv kernels only; biases, norm gains, positional and task
    embeddings are exempt (decaying them only shrinks offsets and scales)."""
    warmup_frac: float = 0.02
    """Linear warm-up from 0.1x lr over this fraction of the steps, then hold_frac at lr, then
    cosine to 0 (MODE_FACTS section 6)."""
    hold_frac: float = 0.08
    ema: bool = True
    ema_max: float = 0.9999
    grad_accum: int = 1
    bf16: bool = False
    """bf16 autocast for the forward pass (weights and optimizer stay fp32)."""
    seed: int = 0
    ckpt_every: int = 500
    log_every: int = 50
    num_workers: int = 0
    val_every: int = 0
    """Every this many steps (0 = never): action MSE of sampled chunks on the validation set,
    with the EMA weights, and the rollout hook."""
    val_windows: int = 256
    freeze_routers: bool = False
    """Fine-tuning: routers frozen and deterministic, load-balancing loss off (the paper)."""
    progress: bool = True
    tensorboard: bool = False
    """Write loss, lr and validation figures to <out>/tensorboard (needs `pip install
    tensorboard`; refused with that hint when it is missing)."""

    def __post_init__(self) -> None:
        check_ints(self, ("steps", "batch_size", "grad_accum", "ckpt_every", "log_every"))
        check_ints(self, ("seed", "num_workers", "val_every", "val_windows"), minimum=0)
        check_finite_numbers(self, ("lr", "beta1", "beta2", "weight_decay", "warmup_frac",
                                    "hold_frac", "ema_max"))
        if not self.lr > 0:
            raise ValueError(f"TrainConfig.lr={self.lr!r}: must be > 0")
        if self.weight_decay < 0:
            raise ValueError(f"TrainConfig.weight_decay={self.weight_decay!r}: must be >= 0")
        for name in ("beta1", "beta2", "ema_max"):
            if not 0 <= getattr(self, name) < 1:
                raise ValueError(f"TrainConfig.{name}={getattr(self, name)!r}: must be in [0, 1)")
        if min(self.warmup_frac, self.hold_frac) < 0 or self.warmup_frac + self.hold_frac > 1:
            raise ValueError("TrainConfig.warmup_frac and hold_frac must be >= 0 with a sum "
                             f"<= 1, got {self.warmup_frac} and {self.hold_frac}")


def lr_factor(step: int, total: int, warmup_frac: float, hold_frac: float) -> float:
    """Multiplier of the base lr at optimizer step `step` (0-based)."""
    warm, hold = int(warmup_frac * total), int(hold_frac * total)
    if step < warm:
        return 0.1 + 0.9 * step / max(warm, 1)
    if step < warm + hold:
        return 1.0
    rest = max(total - warm - hold, 1)
    return 0.5 * (1 + math.cos(math.pi * min(step - warm - hold, rest) / rest))


class EMA:
    """Exponential moving average of the trainable weights; decay warms up as
    1 - (1 + step)^(-2/3), capped at `max_decay`."""

    def __init__(self, model: nn.Module, max_decay: float = 0.9999):
        self.max_decay = max_decay
        self.shadow = {k: v.detach().clone() for k, v in model.state_dict().items()}

    def decay(self, step: int) -> float:
        return min(1 - (1 + step) ** (-2 / 3), self.max_decay)

    @torch.no_grad()
    def update(self, model: nn.Module, step: int) -> None:
        d = self.decay(step)
        for k, v in model.state_dict().items():
            if v.is_floating_point():
                self.shadow[k].mul_(d).add_(v.detach(), alpha=1 - d)
            else:
                self.shadow[k].copy_(v)


def param_groups(policy: nn.Module, weight_decay: float) -> list[dict[str, Any]]:
    decay, no_decay = [], []
    for name, p in policy.named_parameters():
        if not p.requires_grad:
            continue
        exempt = p.dim() < 2 or name.endswith(("pos_emb", "table.weight"))
        (no_decay if exempt else decay).append(p)
    return [{"params": decay, "weight_decay": weight_decay},
            {"params": no_decay, "weight_decay": 0.0}]


def freeze_routers(policy: MoDEPolicy) -> None:
    """Fine-tuning as in the paper: routers frozen (and deterministic), no balance loss."""
    if policy.config.architecture != "mode":
        raise ValueError(f"freeze_routers: a {policy.config.architecture} policy has no routers")
    for block in policy.model.blocks:
        router = block.moe.router
        if router is not None:
            router.requires_grad_(False)
        block.moe.sample_routing = False
    policy.model.cfg.lb_weight = 0.0


def batches(n: int, batch_size: int, seed: int, epoch: int, pos: int) -> Iterator[tuple[list[int], int, int]]:
    """Deterministic shuffled batches from (epoch, pos): yields (indices, epoch', pos') where
    (epoch', pos') is the state after the batch. Partial batches at an epoch end are dropped."""
    if n < batch_size:
        raise ValueError(f"the dataset has {n} windows, fewer than batch_size={batch_size}")
    while True:
        perm = torch.randperm(n, generator=torch.Generator().manual_seed(seed * 1_000_003 + epoch))
        while pos + batch_size <= n:
            idx = perm[pos: pos + batch_size].tolist()
            pos += batch_size
            yield idx, epoch, pos
        epoch, pos = epoch + 1, 0


class Trainer:
    def __init__(self, policy: MoDEPolicy, dataset: "DemoDataset | MixtureDataset",
                 config: TrainConfig,
                 out_dir: str | Path, on_log: Callable[[dict[str, float]], None] | None = None,
                 val_dataset: DemoDataset | None = None,
                 rollout_hook: Callable[[MoDEPolicy, int], dict[str, float]] | None = None):
        """`rollout_hook(eval_policy, step)` runs every val_every steps (e.g. simulator
        rollouts) and returns figures merged into the history."""
        self.policy, self.dataset, self.cfg = policy, dataset, config
        self.val_dataset, self.rollout_hook = val_dataset, rollout_hook
        self.out = Path(out_dir)
        self.ckpt_dir = self.out / "checkpoints"
        self.on_log = on_log
        if config.freeze_routers:
            freeze_routers(policy)
        self.opt = torch.optim.AdamW(param_groups(policy, config.weight_decay), lr=config.lr,
                                     betas=(config.beta1, config.beta2))
        self.ema = EMA(policy, config.ema_max) if config.ema else None
        self.dp = DataParallel()
        self.dp.shard(config.batch_size)             # fail early on an indivisible batch
        self.net = self.dp.wrap(policy)
        self.writer = None
        if config.tensorboard and self.dp.is_main:
            try:
                from torch.utils.tensorboard import SummaryWriter
            except ImportError as err:
                raise ImportError("TrainConfig.tensorboard=True needs the tensorboard package "
                                  f"(pip install tensorboard): {err}") from None
            self.writer = SummaryWriter(str(self.out / "tensorboard"))
        if self.dp.active:
            from .nn.moe import MoELayer
            for module in policy.modules():
                if isinstance(module, MoELayer):
                    module.reduce_fraction = self.dp.mean
        self.gen = torch.Generator().manual_seed(config.seed)      # EDM sigma and noise draws
        self.step = 0
        self.epoch, self.pos = 0, 0
        self.history: list[dict[str, float]] = []

    # ---- checkpoints ---------------------------------------------------------------------
    def save_checkpoint(self) -> Path:
        from safetensors.torch import save_file
        final = self.ckpt_dir / f"step_{self.step:08d}"
        tmp = final.with_name(final.name + ".tmp")
        shutil.rmtree(tmp, ignore_errors=True)
        try:
            self.policy.save_pretrained(tmp)
            if self.ema is not None:
                save_file({k: v.contiguous() for k, v in self.ema.shadow.items()},
                          str(tmp / "ema.safetensors"))
            torch.save({"optimizer": self.opt.state_dict(), "step": self.step,
                        "epoch": self.epoch, "pos": self.pos, "rng": torch.get_rng_state(),
                        "gen": self.gen.get_state(), "history": self.history,
                        "train_config": asdict(self.cfg)}, tmp / "train_state.pt")
        except OSError as err:               # a full disk, a quota: keep the previous one
            shutil.rmtree(tmp, ignore_errors=True)
            previous = self.latest_checkpoint()
            raise OSError(err.errno, f"checkpoint step {self.step} not written to {final} "
                          f"({err.strerror or err}); the previous checkpoint "
                          f"{previous.name if previous else '(none)'} is still in force") from err
        shutil.rmtree(final, ignore_errors=True)
        os.replace(tmp, final)
        atomic_write(self.ckpt_dir / "latest", lambda p: p.write_text(final.name + "\n"))
        return final

    def latest_checkpoint(self) -> Path | None:
        pointer = self.ckpt_dir / "latest"
        if not pointer.is_file():
            return None
        path = self.ckpt_dir / pointer.read_text().strip()
        return path if path.is_dir() else None

    def load_checkpoint(self, path: Path) -> None:
        from safetensors.torch import load_file
        weights = load_file(str(path / "model.safetensors"))
        self.policy.load_state_dict(weights)
        if self.ema is not None:
            self.ema.shadow = load_file(str(path / "ema.safetensors"))
        state = torch.load(path / "train_state.pt", weights_only=True)
        self.opt.load_state_dict(state["optimizer"])
        self.step, self.epoch, self.pos = state["step"], state["epoch"], state["pos"]
        torch.set_rng_state(state["rng"])
        self.gen.set_state(state["gen"])
        self.history = list(state["history"])

    # ---- the loop ------------------------------------------------------------------------
    def fit(self, resume: bool = False, stop_at: int | None = None) -> list[dict[str, float]]:
        """Train to cfg.steps (or stop early at `stop_at`, for tests of interruption)."""
        cfg, policy = self.cfg, self.policy
        if resume:
            latest = self.latest_checkpoint()
            if latest is not None:
                self.load_checkpoint(latest)
        end = min(cfg.steps, stop_at) if stop_at is not None else cfg.steps
        weighted = hasattr(self.dataset, "batch_indices")         # a MixtureDataset
        stream = None if weighted else batches(len(self.dataset), cfg.batch_size, cfg.seed,
                                               self.epoch, self.pos)
        bar = None
        if cfg.progress and self.dp.is_main:
            from .progress import progress_bar
            bar = progress_bar(cfg.steps, "train", initial=self.step)
        lo, hi = self.dp.shard(cfg.batch_size)
        policy.train()
        t0, seen = time.perf_counter(), 0
        while self.step < end:
            factor = lr_factor(self.step, cfg.steps, cfg.warmup_frac, cfg.hold_frac)
            for group in self.opt.param_groups:
                group["lr"] = cfg.lr * factor
            self.opt.zero_grad(set_to_none=True)
            loss_sum, mse_sum, lb_sum = 0.0, 0.0, 0.0
            for micro in range(cfg.grad_accum):
                if weighted:        # a function of (seed, step): resumes exactly
                    idx = self.dataset.batch_indices(cfg.batch_size, cfg.seed,
                                                     self.step * cfg.grad_accum + micro)
                else:
                    idx, self.epoch, self.pos = next(stream)
                batch = collate([self.dataset[i] for i in idx[lo:hi]], policy.config)
                # Normalise by the global count of real steps / world: DDP averages gradients.
                total = self.dp.sum(batch["action_mask"].sum()) / self.dp.world
                draws = BatchDraws(self.gen, cfg.batch_size, lo, hi)
                with torch.autocast("cpu", dtype=torch.bfloat16, enabled=cfg.bf16):
                    loss, info = self.net(batch, generator=draws, mask_total=total)
                (loss / cfg.grad_accum).backward()
                figures = self.dp.mean(torch.stack([loss.detach().float(), info["mse"].float(),
                                                    info["lb_loss"].float()]))
                loss_sum += float(figures[0]) / cfg.grad_accum
                mse_sum += float(figures[1]) / cfg.grad_accum
                lb_sum += float(figures[2]) / cfg.grad_accum
                seen += len(idx)
            if not math.isfinite(loss_sum):
                raise FloatingPointError(f"non-finite loss {loss_sum} at step {self.step}")
            self.opt.step()
            if self.ema is not None:
                self.ema.update(policy, self.step)
            self.step += 1
            record = {"step": self.step, "loss": loss_sum, "mse": mse_sum, "lb_loss": lb_sum,
                      "lr": cfg.lr * factor}
            self.history.append(record)
            if bar is not None:
                bar.update(1)
                if self.step % cfg.log_every == 0 or self.step == end:
                    rate = seen / max(time.perf_counter() - t0, 1e-9)
                    bar.set_postfix(loss=f"{loss_sum:.4f}", lr=f"{record['lr']:.2e}",
                                    samples_s=f"{rate:.0f}", refresh=False)
            if cfg.val_every and self.step % cfg.val_every == 0 and self.dp.is_main:
                record.update(self.validate())
            if self.step % cfg.log_every == 0:
                if self.on_log is not None:
                    self.on_log(record)
                if self.writer is not None:
                    for key, value in record.items():
                        if key != "step":
                            self.writer.add_scalar(f"train/{key}", value, self.step)
            if self.step % cfg.ckpt_every == 0 or self.step == cfg.steps:
                if self.dp.is_main:
                    self.save_checkpoint()
                self.dp.barrier()
        if bar is not None:
            bar.close()
        if self.writer is not None:
            self.writer.flush()
        if self.step == cfg.steps and self.dp.is_main:
            self.export()
        self.dp.barrier()
        return self.history

    def eval_policy(self) -> MoDEPolicy:
        """A copy of the policy carrying the EMA weights (what evaluation should use)."""
        policy = copy.deepcopy(self.policy)
        if self.ema is not None:
            policy.load_state_dict(self.ema.shadow)
        return policy.eval()

    def validate(self) -> dict[str, float]:
        out: dict[str, float] = {}
        if self.val_dataset is None and self.rollout_hook is None:
            return out
        policy = self.eval_policy()
        if self.val_dataset is not None:
            out["val_action_mse"] = action_mse(policy, self.val_dataset, self.cfg.val_windows)
        if self.rollout_hook is not None:
            out.update(self.rollout_hook(policy, self.step))
        self.policy.train()
        return out

    def export(self) -> Path:
        """<out>/policy: the policy with EMA weights (what evaluation should load)."""
        weights = self.ema.shadow if self.ema is not None else None
        self.policy.save_pretrained(self.out / "policy", state_dict=weights)
        (self.out / "train_config.json").write_text(json.dumps(
            {**asdict(self.cfg), "world_size": self.dp.world}, indent=2) + "\n")
        (self.out / "history.json").write_text(json.dumps(self.history) + "\n")
        return self.out / "policy"


@torch.no_grad()
def action_mse(policy: MoDEPolicy, dataset: DemoDataset, n: int = 256, seed: int = 0,
               batch_size: int = 64) -> float:
    """Masked MSE (environment units) between sampled chunks and the demonstrated ones."""
    g = torch.Generator().manual_seed(seed)
    idx = torch.randperm(len(dataset), generator=g)[:n].tolist()
    total, count = 0.0, 0.0
    for start in range(0, len(idx), batch_size):
        batch = collate([dataset[i] for i in idx[start: start + batch_size]], policy.config)
        noise = torch.randn(batch["action"].shape, generator=g)
        pred = policy.predict_action_chunk(batch, noise=noise)
        err = ((pred - batch["action"]) ** 2).mean(-1) * batch["action_mask"]
        total += float(err.sum())
        count += float(batch["action_mask"].sum())
    return total / max(count, 1.0)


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
    from dataclasses import fields

    from .data import NormStats
    from .nn.denoisers import preset as denoiser_preset
    from .nn import count_parameters
    from .policy import PolicyConfig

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
