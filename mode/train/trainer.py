"""Training a MoDEPolicy on demonstrations: the loop, atomic checkpoints and exact resume.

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
import logging
import math
import os
import shutil
import time
from dataclasses import asdict
from pathlib import Path
from typing import Callable

import torch

from ..data import DemoDataset, collate
from ..data.mixture import MixtureDataset
from ..nn import MoDE
from ..policy import MoDEPolicy
from ..utils.atomic import atomic_write
from ..utils.draws import BatchDraws
from .config import COMPILE_MIN_STEPS, TrainConfig
from .device import autocast, resolve_device
from .distributed import DataParallel, local_rank
from .loader import make_loader, step_indices
from .optim import EMA, lr_factor, param_groups

log = logging.getLogger(__name__)


def compile_wanted(config: TrainConfig, device: torch.device) -> bool:
    """TrainConfig.compile resolved: "auto" is on for CPU runs of at least COMPILE_MIN_STEPS
    steps with a C++ compiler on the PATH (torch.compile's CPU code needs one), logged."""
    if config.compile != "auto":
        return config.compile == "on"
    compiler = shutil.which(os.environ.get("CXX", "c++")) or shutil.which("g++")
    wanted = device.type == "cpu" and config.steps >= COMPILE_MIN_STEPS and compiler is not None
    log.info("TrainConfig.compile='auto': %s (%s, %d steps, C++ compiler %s)",
             "on" if wanted else "off", device, config.steps, compiler or "none")
    return wanted


def freeze_routers(policy: MoDEPolicy) -> None:
    """Fine-tuning as in the paper: routers frozen (and deterministic), no balance loss."""
    if policy.config.architecture != "mode":
        raise ValueError(f"freeze_routers: a {policy.config.architecture} policy has no routers")
    policy.model.freeze_routers()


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
        self.device = resolve_device(config.device, local_rank())   # before any work
        if config.fp16 and self.device.type != "cuda":
            raise ValueError(f"TrainConfig.fp16: fp16 autocast with a gradient scaler is for "
                             f"CUDA GPUs; on {self.device} use bf16=true")
        if config.freeze_routers:
            freeze_routers(policy)
        policy.to(self.device)
        self.compiled = compile_wanted(config, self.device)
        if self.compiled:
            policy.model.compile()           # in place: the state dict keeps its names
        self.opt = torch.optim.AdamW(param_groups(policy, config.weight_decay), lr=config.lr,
                                     betas=(config.beta1, config.beta2))
        self.ema = EMA(policy, config.ema_max) if config.ema else None
        self.scaler = torch.amp.GradScaler("cuda") if config.fp16 else None
        self.dp = DataParallel(self.device)
        self.dp.shard(config.batch_size)             # fail early on an indivisible batch
        self.net = self.dp.wrap(policy, self.device)
        self.writer = None
        if config.tensorboard and self.dp.is_main:
            try:
                from torch.utils.tensorboard import SummaryWriter
            except ImportError as err:
                raise ImportError("TrainConfig.tensorboard=True needs the tensorboard package "
                                  f"(pip install tensorboard): {err}") from None
            self.writer = SummaryWriter(str(self.out / "tensorboard"))
        if self.dp.active and isinstance(policy.model, MoDE):
            policy.model.set_fraction_reducer(self.dp.mean)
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
                save_file({k: v.detach().cpu().contiguous() for k, v in self.ema.shadow.items()},
                          str(tmp / "ema.safetensors"))
            state = {"optimizer": self.opt.state_dict(), "step": self.step,
                     "epoch": self.epoch, "pos": self.pos, "rng": torch.get_rng_state(),
                     "gen": self.gen.get_state(), "history": self.history,
                     "train_config": asdict(self.cfg)}
            if self.device.type == "cuda":
                state["cuda_rng"] = torch.cuda.get_rng_state(self.device)
            if self.scaler is not None:
                state["scaler"] = self.scaler.state_dict()
            torch.save(state, tmp / "train_state.pt")
        except OSError as err:               # a full disk, a quota: keep the previous one
            shutil.rmtree(tmp, ignore_errors=True)
            previous = self.latest_checkpoint()
            raise OSError(err.errno, f"checkpoint step {self.step} not written to {final} "
                          f"({err.strerror or err}); the previous checkpoint "
                          f"{previous.name if previous else '(none)'} is still in force") from err
        shutil.rmtree(final, ignore_errors=True)
        os.replace(tmp, final)
        atomic_write(self.ckpt_dir / "latest", lambda p: p.write_text(final.name + "\n"))
        self.prune_checkpoints()
        return final

    def prune_checkpoints(self) -> None:
        """Keep the newest keep_last checkpoints (all with keep_last=0); the one `latest`
        names is the newest, so it always stays."""
        if not self.cfg.keep_last:
            return
        done = sorted(p for p in self.ckpt_dir.glob("step_*")
                      if p.is_dir() and not p.name.endswith(".tmp"))
        for old in done[:-self.cfg.keep_last]:
            shutil.rmtree(old, ignore_errors=True)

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
            self.ema.shadow = load_file(str(path / "ema.safetensors"), device=str(self.device))
        state = torch.load(path / "train_state.pt", weights_only=True, map_location="cpu")
        self.opt.load_state_dict(state["optimizer"])
        self.step, self.epoch, self.pos = state["step"], state["epoch"], state["pos"]
        torch.set_rng_state(state["rng"])
        if "cuda_rng" in state and self.device.type == "cuda":
            torch.cuda.set_rng_state(state["cuda_rng"], self.device)
        if self.scaler is not None and "scaler" in state:
            self.scaler.load_state_dict(state["scaler"])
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
        lo, hi = self.dp.shard(cfg.batch_size)
        # The trainer walks the index lists itself (the data-order state it checkpoints); the
        # loader walks the same lists from the same state, its workers ahead of it.
        state = (self.dataset, cfg.batch_size, cfg.seed, self.epoch, self.pos,
                 self.step * cfg.grad_accum)
        stream = step_indices(*state)
        loader = make_loader(self.dataset, policy.config, step_indices(*state), lo, hi,
                             cfg.num_workers, pin_memory=self.device.type == "cuda")
        params = [p for p in policy.parameters() if p.requires_grad]
        bar = None
        if cfg.progress and self.dp.is_main:
            from ..utils.progress import progress_bar
            bar = progress_bar(cfg.steps, "train", initial=self.step)
        policy.train()
        t0, seen = time.perf_counter(), 0
        while self.step < end:
            factor = lr_factor(self.step, cfg.steps, cfg.warmup_frac, cfg.hold_frac)
            for group in self.opt.param_groups:
                group["lr"] = cfg.lr * factor
            self.opt.zero_grad(set_to_none=True)
            loss_sum, mse_sum, lb_sum = 0.0, 0.0, 0.0
            for _ in range(cfg.grad_accum):
                idx, self.epoch, self.pos = next(stream)
                batch = to_device(next(loader), self.device)
                # Normalise by the global count of real steps / world: DDP averages gradients.
                total = self.dp.sum(batch["action_mask"].sum()) / self.dp.world
                draws = BatchDraws(self.gen, cfg.batch_size, lo, hi, device=self.device)
                with autocast(self.device, cfg.bf16, cfg.fp16):
                    loss, info = self.net(batch, generator=draws, mask_total=total)
                scaled = loss / cfg.grad_accum
                (self.scaler.scale(scaled) if self.scaler is not None else scaled).backward()
                figures = self.dp.mean(torch.stack([loss.detach().float(), info["mse"].float(),
                                                    info["lb_loss"].float()]))
                loss_sum += float(figures[0]) / cfg.grad_accum
                mse_sum += float(figures[1]) / cfg.grad_accum
                lb_sum += float(figures[2]) / cfg.grad_accum
                seen += len(idx)
            if not math.isfinite(loss_sum):
                raise FloatingPointError(f"non-finite loss {loss_sum} at step {self.step}")
            if self.scaler is not None:
                self.scaler.unscale_(self.opt)
            grad_norm = clip_gradients(params, cfg.grad_clip)
            if self.scaler is not None:
                self.scaler.step(self.opt)
                self.scaler.update()
            else:
                self.opt.step()
            if self.ema is not None:
                self.ema.update(policy, self.step)
            self.step += 1
            record = {"step": self.step, "loss": loss_sum, "mse": mse_sum, "lb_loss": lb_sum,
                      "lr": cfg.lr * factor, "grad_norm": grad_norm}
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
        del loader                                   # stops its workers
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


def to_device(batch: dict, device: torch.device) -> dict:
    """The batch's tensors on `device` (instruction lists stay as they are)."""
    if device.type == "cpu":
        return batch
    return {k: v.to(device, non_blocking=True) if isinstance(v, torch.Tensor) else v
            for k, v in batch.items()}


def clip_gradients(params: list[torch.Tensor], max_norm: float) -> float:
    """The global L2 norm of the gradients (before clipping); scales them to `max_norm` when
    it is exceeded (max_norm 0: no clipping, the gradients are left untouched)."""
    grads = [p.grad for p in params if p.grad is not None]
    if not grads:
        return 0.0
    norm = torch.nn.utils.get_total_norm(grads)
    if max_norm > 0:
        torch.nn.utils.clip_grads_with_norm_(params, max_norm, norm)
    return float(norm)


@torch.no_grad()
def action_mse(policy: MoDEPolicy, dataset: DemoDataset, n: int = 256, seed: int = 0,
               batch_size: int = 64) -> float:
    """Masked MSE (environment units) between sampled chunks and the demonstrated ones."""
    g = torch.Generator().manual_seed(seed)
    idx = torch.randperm(len(dataset), generator=g)[:n].tolist()
    total, count = 0.0, 0.0
    for start in range(0, len(idx), batch_size):
        device = next(policy.parameters()).device
        batch = to_device(collate([dataset[i] for i in idx[start: start + batch_size]],
                                  policy.config), device)
        noise = torch.randn(batch["action"].shape, generator=g).to(device)
        pred = policy.predict_action_chunk(batch, noise=noise)
        err = ((pred - batch["action"]) ** 2).mean(-1) * batch["action_mask"]
        total += float(err.sum())
        count += float(batch["action_mask"].sum())
    return total / max(count, 1.0)
