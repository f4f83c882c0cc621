"""Issue 29's fit-against-generalisation diagnosis: a diagnosis run's error on the windows it
trained on and on demonstrations it never saw, at every checkpoint.

For each checkpoint (EMA weights) of a diagnose.py run this measures, on fixed windows of the
run's training file and of a held-out file (the same expert on layouts it did not train on:
`mode collect libero --first-attempt 1000`), with fixed noise:
- the denoising error ||D(a + sigma n) - a||^2 at the sampling schedule's sigmas (as routed:
  deterministic top-k, what inference runs), mean over sigmas;
- the action error of the policy's sampled chunk (the full DDIM sampler from fixed noise)
  against the demonstrated chunk, in normalised units: what the policy would do there.
Both gaps growing while the training errors fall is overfitting; success falling with them
explains a curve that peaks before the end of training.

  python experiments/heldout_error.py runs/libero_object/diag_mode_15000steps_seed0 \
      --held-out runs/libero_object/libero_object_heldout_5.hdf5

Writes <run>/evals/heldout.json; a checkpoint already measured there is kept.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import torch

import mode
from common import git_commit, run_setup
from diagnose import checkpoint_policy
from expert_pairs import denoising_error, write
from mode.data import collate, open_dataset
from mode.diffusion import get_sigmas


def windows(path: str, policy: mode.MoDEPolicy, n: int, seed: int = 0) -> dict:
    """n windows of a demonstration file (all when it has fewer), fixed by `seed`."""
    cfg = policy.config
    dataset = open_dataset(path, [cfg.state_key], chunk=cfg.model.action_horizon)
    g = torch.Generator().manual_seed(seed)
    idx = torch.randperm(len(dataset), generator=g)[:n].tolist()
    return collate([dataset[i] for i in idx], cfg)


@torch.no_grad()
def errors(policy: mode.MoDEPolicy, batch: dict, seed: int = 0) -> dict:
    cfg = policy.config
    policy.eval()
    cond = policy.encode(batch)
    actions = policy.stats.normalize_actions(batch["action"], None)
    mask = batch["action_mask"].unsqueeze(-1)
    g = torch.Generator().manual_seed(seed)
    noise = torch.randn(actions.shape, generator=g)
    sigmas = get_sigmas(cfg.schedule, cfg.steps, cfg.sigma_min, cfg.sigma_max)[:-1].float()
    per_sigma = denoising_error(policy.edm, policy.model, cond, actions, mask, noise, sigmas)
    start = torch.randn(actions.shape, generator=g)
    sampled = mode.sample(policy.model, cond, start, steps=cfg.steps, schedule=cfg.schedule,
                          sigma_min=cfg.sigma_min, sigma_max=cfg.sigma_max, edm=policy.edm)
    action_error = float(((sampled - actions) ** 2 * mask).sum() /
                         (mask.sum() * actions.shape[-1]))
    return {"denoising": sum(per_sigma) / len(per_sigma), "per_sigma": per_sigma,
            "action": action_error, "windows": int(actions.shape[0])}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("run", type=Path, help="a diagnose.py run directory")
    p.add_argument("--held-out", required=True, help="HDF5 demonstrations the run never saw")
    p.add_argument("--steps", type=int, nargs="*", default=None,
                   help="checkpoints to measure (default: every one the run kept)")
    p.add_argument("--windows", type=int, default=1024)
    p.add_argument("--threads", type=int, default=0)
    args = p.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    run = args.run
    resolved = json.loads((run / "resolved_config.json").read_text())
    train_file = resolved["data"][0]["path"]
    kept = sorted(int(c.name.split("_")[1]) for c in (run / "checkpoints").glob("step_*"))
    steps = sorted(args.steps) if args.steps else kept
    missing = [s for s in steps if s not in kept]
    if missing:
        raise SystemExit(f"{run}: no checkpoints at steps {missing} (kept: {kept})")
    setup = run_setup(run)
    target = run / "evals" / "heldout.json"
    record = json.loads(target.read_text()) if target.is_file() else {
        "format": "mode-heldout-error/1", "run": run.name, "setup": setup,
        "train_file": train_file,
        "held_out_file": str(args.held_out), "windows": args.windows, "steps": {}}
    if record["held_out_file"] != str(args.held_out) or record["windows"] != args.windows:
        raise SystemExit(f"{target} measured another held-out file or window count; move it "
                         "aside to measure these")
    for step in steps:
        if str(step) in record["steps"]:
            continue
        t0 = time.perf_counter()
        policy = mode.MoDEPolicy.from_pretrained(
            checkpoint_policy(run / "checkpoints" / f"step_{step:08d}", raw=False))
        row = {"train": errors(policy, windows(train_file, policy, args.windows)),
               "held_out": errors(policy, windows(str(args.held_out), policy, args.windows)),
               "measure_s": time.perf_counter() - t0}
        record["steps"][str(step)] = row
        record.update(git=git_commit(), machine=mode.inference.native.cpu_info())
        write(target, record)
        print(f"{run.name} step {step}: denoising train {row['train']['denoising']:.4f} "
              f"held-out {row['held_out']['denoising']:.4f}; action train "
              f"{row['train']['action']:.4f} held-out {row['held_out']['action']:.4f}",
              flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
