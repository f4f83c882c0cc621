"""Issue 29's fixed-expert-pair diagnosis: does a trained MoDE use its noise-dependent routing,
or would one fixed pair of experts at every noise level do as well?

For a diagnosis checkpoint (diagnose.py's run directories) this measures, on fixed training
windows, fixed noise and the sampling schedule's sigmas, the denoising error ||D(a + sigma n) - a||^2
of the policy as routed (deterministic top-k, what inference runs) and with every layer pinned to
each pair of experts at every step (equal weights 1/k: the routers' last layer set to a constant).
With --eval-episodes the best and the worst pinned pair are also evaluated in simulation, on
the same episode set as the routed checkpoint (diagnose.py's evals/).

  python experiments/expert_pairs.py runs/libero_object/diag_mode_4000steps_seed0 --step 4000

Writes <run>/evals/pairs_step_<n>.json; resumable (a finished simulation is not rerun).
"""

from __future__ import annotations

import argparse
import copy
import functools
import itertools
import json
import sys
import time
from pathlib import Path

import torch

import mode
from common import SETUPS, check_episodes, evaluate_setup, git_commit, run_setup
from diagnose import checkpoint_policy
from mode.data import collate, open_dataset
from mode.diffusion import get_sigmas
from mode.utils.atomic import atomic_write


def pin_routers(model: mode.MoDE, pair: tuple[int, ...]) -> mode.MoDE:
    """`model` with every router's output fixed: probability 1/k on `pair`, ~0 elsewhere, at
    every noise level (the last Linear's weight zeroed, its bias 0 on the pair, -1e4 off it)."""
    with torch.no_grad():
        for block in model.blocks:
            last = block.moe.router.net[-1]
            last.weight.zero_()
            last.bias.fill_(-1e4)
            last.bias[list(pair)] = 0.0
    return model


@torch.no_grad()
def denoising_error(edm: mode.EDM, model: mode.MoDE, cond: dict, actions: torch.Tensor,
                    mask: torch.Tensor, noise: torch.Tensor, sigmas: torch.Tensor) -> list[float]:
    """Per sigma: the mean over windows, steps and action dimensions of (D(a + sigma n) - a)^2
    for normalised actions a [B, chunk, A], with the padded steps (mask [B, chunk, 1] 0) left
    out. The conditioning `cond` is the policy's, encoded once: pinning changes no encoder."""
    model.eval()
    out = []
    for s in sigmas.tolist():
        sigma = torch.full((actions.shape[0],), s)
        d, _ = edm.denoise(model, actions + s * noise, sigma, cond)
        err = ((d - actions) ** 2 * mask).sum() / (mask.sum() * actions.shape[-1])
        out.append(float(err))
    return out


def write(target: Path, record: dict) -> None:
    target.parent.mkdir(parents=True, exist_ok=True)
    atomic_write(target, lambda p: p.write_text(json.dumps(record, indent=1) + "\n"))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("run", type=Path, help="a diagnose.py run directory")
    p.add_argument("--step", type=int, required=True, help="the checkpoint's training step")
    p.add_argument("--windows", type=int, default=1024, help="training windows measured")
    p.add_argument("--eval-episodes", type=int, default=0,
                   help="per task, for the best and the worst pinned pair (0: no simulation)")
    p.add_argument("--workers", type=int, default=1)
    p.add_argument("--threads", type=int, default=0)
    args = p.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    run = args.run
    resolved = json.loads((run / "resolved_config.json").read_text())
    setup = run_setup(run)
    folder = checkpoint_policy(run / "checkpoints" / f"step_{args.step:08d}", raw=False)
    policy = mode.MoDEPolicy.from_pretrained(folder)
    cfg = policy.config
    if not isinstance(policy.model, mode.MoDE) or policy.model.cfg.n_routed_experts < 2:
        raise SystemExit(f"{run}: no routers to pin (a dense twin?)")
    dataset = open_dataset(resolved["data"][0]["path"], [cfg.state_key],
                           chunk=cfg.model.action_horizon)
    g = torch.Generator().manual_seed(0)
    idx = torch.randperm(len(dataset), generator=g)[: args.windows].tolist()
    batch = collate([dataset[i] for i in idx], cfg)
    noise = torch.randn(batch["action"].shape, generator=g)
    sigmas = get_sigmas(cfg.schedule, cfg.steps, cfg.sigma_min, cfg.sigma_max)[:-1].float()
    t0 = time.perf_counter()
    policy.eval()
    with torch.no_grad():
        cond = policy.encode(batch)
    measure = functools.partial(denoising_error, policy.edm, cond=cond,
                                actions=policy.stats.normalize_actions(batch["action"], None),
                                mask=batch["action_mask"].unsqueeze(-1), noise=noise,
                                sigmas=sigmas)
    routed = measure(policy.model)
    E, k = policy.model.cfg.n_routed_experts, policy.model.cfg.routed_top_k
    pairs = {"-".join(map(str, pair)): measure(pin_routers(copy.deepcopy(policy.model), pair))
             for pair in itertools.combinations(range(E), k)}
    mean = lambda v: sum(v) / len(v)  # noqa: E731
    record = {"format": "mode-expert-pairs/1", "run": run.name, "setup": setup,
              "step": args.step, "windows": len(idx), "sigmas": sigmas.tolist(),
              "routed": {"per_sigma": routed, "mean": mean(routed)},
              "pairs": {name: {"per_sigma": v, "mean": mean(v)} for name, v in pairs.items()},
              "measure_s": time.perf_counter() - t0, "git": git_commit(),
              "machine": mode.inference.native.cpu_info()}
    ranked = sorted(pairs, key=lambda n: mean(pairs[n]))
    record["best"], record["worst"] = ranked[0], ranked[-1]
    target = run / "evals" / f"pairs_step_{args.step:08d}.json"
    if target.is_file():                   # keep simulations already done
        record["simulated"] = json.loads(target.read_text()).get("simulated", {})
    if args.eval_episodes:
        done = record.setdefault("simulated", {})
        for name in (record["best"], record["worst"]):
            if name in done:
                continue
            pair = tuple(int(i) for i in name.split("-"))
            pinned_dir = run / "eval_out" / f"pairs_{args.step:08d}_{name}" / "policy"
            if not (pinned_dir / "config.json").is_file():
                pinned = mode.MoDEPolicy.from_pretrained(folder)
                pin_routers(pinned.model, pair)
                pinned.save_pretrained(pinned_dir)
            info = evaluate_setup(setup, pinned_dir, SETUPS[setup].tasks, args.eval_episodes,
                                  0, pinned_dir.parent, args.workers, True)
            check_episodes(info, f"{run} pair {name}")
            done[name] = {"success_mean": info["aggregate"]["success_mean"],
                          "episodes_per_task": args.eval_episodes,
                          "outcomes": [[e["task"], e["episode"], bool(e["success"])]
                                       for e in info["episodes"]],
                          "machine": info["machine"]}
            write(target, record)               # each simulation kept as it finishes
    write(target, record)
    print(f"{run.name} step {args.step}: routed {record['routed']['mean']:.4f}; pinned pairs "
          + ", ".join(f"{n} {mean(pairs[n]):.4f}" for n in ranked))
    return 0


if __name__ == "__main__":
    sys.exit(main())
