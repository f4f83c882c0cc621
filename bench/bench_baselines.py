"""MoDE beside the paper's baselines (DP-CNN, DP-T): parameters, FLOPs and CPU latency.

In one run and one process, on the paper's token layout (goal 512, two 512-d observation tokens,
7-d actions, chunk 10), batch 1 by default, for the "small" and "paper" presets of each:
  mode_eager        MoDE through mode.sample (router + loop over experts)
  mode_cached       mode.compile_cached (native packed kernels, fp32)
  dp_cnn_eager      DP-CNN through mode.sample (not cacheable: no noise-routed experts)
  dp_t_eager        DP-T through mode.sample
FLOPs per forward come from torch.utils.flop_counter on one denoiser call (the same counter for
every architecture, so they compare; for MoDE it also counts the router, which caching removes).
Latency: medians (p25/p75) of full 10-step samplings and of one denoising step.

  python bench/bench_baselines.py [--presets small,paper] [--batch 1]
Writes bench/results/baselines.json and prints a Markdown table.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
from pathlib import Path

import torch

import mode
from mode.bench import step_and_chunk, timed
from mode.nn.registry import build_denoiser, preset

LAYOUT = dict(action_dim=7, action_horizon=10, goal_dim=512, obs_dim=512, n_obs_tokens=2)
ARCHS = {"mode": "mode", "dp_cnn": "dp-cnn", "dp_t": "dp-t"}


def forward_flops(model, cond, x) -> int:
    from torch.utils.flop_counter import FlopCounterMode
    with torch.inference_mode(), FlopCounterMode(display=False) as counter:
        mode.EDM.for_model(model).denoise(model, x, torch.full((x.shape[0],), 0.5), cond)
    return counter.get_total_flops()


def case(name: str, arch: str, batch: int, repeats: int, budget: float) -> list[dict]:
    torch.manual_seed(0)
    model = build_denoiser(preset(arch, name, **LAYOUT)).eval()
    g = torch.Generator().manual_seed(1)
    cond = {"goal": torch.randn(batch, 512, generator=g),
            "obs": torch.randn(batch, 2, 512, generator=g)}
    noise = torch.randn(batch, 10, 7, generator=g)
    x = noise * 2.0
    counts = mode.count_parameters(model)
    flops = forward_flops(model, cond, x)
    runs = [(f"{arch.replace('-', '_')}_eager", None)]
    if arch == "mode":
        runs.append(("mode_cached", mode.compile_cached(model, precision="float32",
                                                     threads=torch.get_num_threads())))
    rows = []
    for method, fast in runs:
        # Step 5 of the 10-step schedule; the eager forward runs at sigma 2.0 (a mid-schedule
        # level: the cost of a forward does not depend on sigma).
        step, chunk = step_and_chunk(model, fast, cond, noise, 5, 2.0)
        row = {"preset": name, "architecture": arch, "method": method, "batch": batch,
               "params_total": counts["total"], "params_active": counts["active"],
               "flops_per_forward": flops, "step": timed(step, repeats, budget),
               "chunk": timed(chunk, max(3, repeats // 2), budget)}
        row["GFLOPs"] = flops / row["step"]["median_s"] / 1e9
        rows.append(row)
        print(f"{name:5s} {method:12s} {counts['active'] / 1e6:7.1f}M active "
              f"{flops / 1e9:7.2f} GFLOP/fwd {row['step']['median_s'] * 1e3:8.1f} ms/step "
              f"{row['chunk']['median_s'] * 1e3:9.1f} ms/chunk", flush=True)
    return rows


def table(rows: list[dict]) -> str:
    out = ["| preset | method | params total | params active | GFLOP / forward | ms / step | "
           "ms / 10-step chunk |", "| --- | --- | ---: | ---: | ---: | ---: | ---: |"]
    for r in rows:
        out.append(f"| {r['preset']} | {r['method']} | {r['params_total'] / 1e6:.1f}M | "
                   f"{r['params_active'] / 1e6:.1f}M | {r['flops_per_forward'] / 1e9:.2f} | "
                   f"{r['step']['median_s'] * 1e3:.1f} | {r['chunk']['median_s'] * 1e3:.0f} |")
    return "\n".join(out)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--presets", default="small,paper")
    p.add_argument("--batch", type=int, default=1)
    p.add_argument("--repeats", type=int, default=10)
    p.add_argument("--budget", type=float, default=20.0, help="seconds per timing at most")
    p.add_argument("--out", default=str(Path(__file__).parent / "results" / "baselines.json"))
    args = p.parse_args(argv)
    rows = []
    for name in args.presets.split(","):
        for arch in ARCHS.values():
            rows += case(name, arch, args.batch, args.repeats, args.budget)
    result = {"machine": {"cpu": platform.processor() or platform.machine(),
                          "threads": torch.get_num_threads(), "torch": torch.__version__},
              "layout": LAYOUT, "rows": rows}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=2) + "\n")
    print(table(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
