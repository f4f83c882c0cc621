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
import math
import os
import shutil
import time
from dataclasses import asdict
from pathlib import Path
from typing import Callable, Iterator

import torch

from ..data import DemoDataset, collate
from ..data.mixture import MixtureDataset
from ..nn import MoDE
from ..policy import MoDEPolicy
from ..utils.atomic import atomic_write
from ..utils.draws import BatchDraws
from .config import TrainConfig
from .distributed import DataParallel
from .optim import EMA, lr_factor, param_groups


def freeze_routers(policy: MoDEPolicy) -> None:
    """Fine-tuning as in the paper: routers frozen (and deterministic), no balance loss."""
    if policy.config.architecture != "mode":
        raise ValueError(f"freeze_routers: a {policy.config.architecture} policy has no routers")
    policy.model.freeze_routers()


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
            from ..utils.progress import progress_bar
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
