"""Expert usage by noise level (the paper's Figures 7 and 11) from a trained noise-routed MoDE.

Under noise routing a router's decision is a function of sigma alone, so the usage map is exact,
not an average over data: for each layer, the router probability of every expert over a
log-spaced sweep of sigma, with the experts inference would pick (top-k) marked, and the pair the
10-step DDIM schedule actually uses.

  python experiments/expert_usage.py --policy runs/mode_seed0/policy --out docs/expert_usage.png
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch

import mode
from mode.diffusion import get_sigmas


@torch.no_grad()
def usage(model: mode.MoDE, sigmas: torch.Tensor) -> torch.Tensor:
    """[L, S, E] router probabilities at each sigma."""
    if model.cfg.routing != "noise":
        raise ValueError("expert usage by noise level needs routing='noise'")
    edm = mode.EDM.for_model(model)
    e = model.noise_emb(edm.scalings(sigmas)[3])                  # [S, D]
    probs = []
    for block in model.blocks:
        router = block.moe.router
        probs.append(router(e) if router is not None else torch.ones(len(sigmas), 1))
    return torch.stack(probs)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--policy", required=True)
    p.add_argument("--out", default="expert_usage.png")
    p.add_argument("--points", type=int, default=64)
    args = p.parse_args(argv)
    policy = mode.MoDEPolicy.from_pretrained(args.policy)
    model, cfg = policy.model, policy.config
    sweep = torch.logspace(torch.log10(torch.tensor(cfg.sigma_min)),
                           torch.log10(torch.tensor(cfg.sigma_max)), args.points)
    probs = usage(model, sweep)                                  # [L, S, E]
    schedule = get_sigmas(cfg.schedule, cfg.steps, cfg.sigma_min, cfg.sigma_max)[:-1].float()
    picked = usage(model, schedule).topk(model.cfg.routed_top_k, dim=-1).indices
    Path(args.out).with_suffix(".json").write_text(json.dumps(
        {"sigmas": sweep.tolist(), "probs": probs.tolist(), "schedule": schedule.tolist(),
         "schedule_experts": picked.tolist()}, indent=1) + "\n")
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    L = probs.shape[0]
    fig, axes = plt.subplots(L, 1, figsize=(7, 1.3 * L + 0.8), sharex=True, squeeze=False)
    for l, ax in enumerate(axes[:, 0]):
        im = ax.imshow(probs[l].T.numpy(), aspect="auto", origin="lower", cmap="viridis",
                       vmin=0, vmax=float(probs.max()),
                       extent=(0, args.points, -0.5, probs.shape[-1] - 0.5))
        fig.colorbar(im, ax=ax, pad=0.01)
        ax.set_ylabel(f"layer {l}\nexpert")
    ticks = torch.linspace(0, args.points - 1, 6).long()
    axes[-1, 0].set_xticks(ticks.tolist(), [f"{sweep[i]:.3g}" for i in ticks])
    axes[-1, 0].set_xlabel("noise level sigma")
    fig.suptitle("router probability per expert by noise level")
    fig.tight_layout()
    fig.savefig(args.out, dpi=110)
    print(f"wrote {args.out} and {Path(args.out).with_suffix('.json')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
