"""Training throughput: optimizer steps/s and samples/s of `mode train`'s Trainer for the small
and paper presets, with state observations and with two 128x128 cameras, on the CPU (and on
CUDA where a GPU is present), with 0 and 2 DataLoader workers.

  python bench/bench_train.py                                   # ~10 min on 2 cores
  python bench/bench_train.py --presets small --obs state --workers 0,2
  python bench/bench_train.py --presets demo --obs state --workers 0 --compile both --bf16 both
Writes bench/results/train.json (the CPU, torch and every case with its median step time).
Synthetic demonstrations (random states, actions and images) of the shapes Meta-World gives:
what is measured is the cost of a step, not learning. Each case also gives its FLOPs per
training step (torch's FlopCounterMode over one forward + backward: matmuls, convolutions and
attention) and the achieved GFLOP/s as a fraction of the fp32 GEMM rate measured in the same
run (torch.mm of [B * tokens, D] x [D, 4D] at the case's own sizes, on the same threads).
"demo" is `mode demo`'s configuration (D=128, 4 layers, batch 128).
"""

from __future__ import annotations

import argparse
import itertools
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

import mode
from mode.bench import cpu_info, timed
from mode.train import Trainer, prepare_run

BATCH = {("small", "cpu"): 32, ("paper", "cpu"): 8, ("small", "cuda"): 128,
         ("paper", "cuda"): 128, ("demo", "cpu"): 128, ("demo", "cuda"): 128}
# Presets beyond the denoiser's: the demo's width on the small preset.
PRESETS = {"small": ("small", {}), "paper": ("paper", {}),
           "demo": ("small", {"embed_dim": 128, "n_heads": 4})}


def train_flops(policy: mode.MoDEPolicy, dataset, n: int) -> int:
    """FLOPs of one training step's forward + backward on n windows (eager, on the CPU, before
    the Trainer moves or compiles the policy; not timed)."""
    from torch.utils.flop_counter import FlopCounterMode
    from mode.data import collate
    batch = collate([dataset[i] for i in range(n)], policy.config)
    counter = FlopCounterMode(display=False)
    with counter:
        loss, _ = policy(batch, generator=torch.Generator().manual_seed(0))
        loss.backward()
    policy.zero_grad(set_to_none=True)
    return int(counter.get_total_flops())


def gemm_gflops(m: int, d: int, device: str, repeats: int = 20) -> float:
    """Median fp32 GFLOP/s of torch.mm [m, d] x [d, 4d] on this process's threads."""
    a = torch.randn(m, d, device=device)
    b = torch.randn(d, 4 * d, device=device)
    done = torch.cuda.synchronize if device == "cuda" else (lambda: None)
    median = timed(lambda: (torch.mm(a, b), done()), repeats, budget_s=10)["median_s"]
    return 2 * m * d * 4 * d / median / 1e9


def write_data(path: Path, cameras: list[str], episodes: int = 12, length: int = 60) -> str:
    rng = np.random.default_rng(0)
    eps = []
    for k in range(episodes):
        obs = {"state": rng.normal(size=(length, 39)).astype(np.float32)}
        for cam in cameras:
            obs[f"{cam}_image"] = rng.integers(0, 255, (length, 128, 128, 3), dtype=np.uint8)
        eps.append({"actions": rng.uniform(-1, 1, (length, 4)).astype(np.float32), "obs": obs,
                    "instruction": f"task {k % 4}"})
    mode.write_demos(path, eps, attrs={"env": "synthetic"})
    return str(path)


def measure(data: str, preset: str, cameras: list[str], device: str, workers: int,
            warm: int, steps: int, bf16: bool, compiled: bool = False) -> dict:
    batch = BATCH[(preset, device)]
    base, model = PRESETS[preset]
    stamps: list[float] = []
    with tempfile.TemporaryDirectory() as out:
        run = prepare_run(data, out, preset=base, cameras=cameras,
                          state_key="state",
                          overrides={"steps": warm + steps, "batch_size": batch,
                                     "progress": False, "ckpt_every": warm + steps,
                                     "log_every": 1, "device": device, "num_workers": workers,
                                     "bf16": bf16, "task_dim": 64,
                                     "compile": "on" if compiled else "off",
                                     **model})
        flops = train_flops(run.policy, run.dataset, batch)
        trainer = Trainer(run.policy, run.dataset, run.train_config, out,
                          on_log=lambda r: stamps.append(time.perf_counter()))
        t0 = time.perf_counter()
        trainer.fit()
        wall = time.perf_counter() - t0
        cfg = run.policy.model.cfg
        gemm = gemm_gflops(batch * cfg.n_tokens, cfg.embed_dim, device)
    per_step = [b - a for a, b in zip(stamps[warm - 1:], stamps[warm:])]
    step_s = statistics.median(per_step)
    achieved = flops / step_s / 1e9
    return {"preset": preset, "obs": "state+2 cameras" if cameras else "state",
            "device": device, "num_workers": workers, "batch_size": batch, "bf16": bf16,
            "compile": compiled, "step_s_median": step_s, "steps_per_s": 1 / step_s,
            "samples_per_s": batch / step_s, "measured_steps": len(per_step), "wall_s": wall,
            "first_step_s": stamps[0] - t0, "flops_per_step": flops,
            "achieved_GFLOPs": achieved, "gemm_fp32_GFLOPs": gemm,
            "fraction_of_gemm": achieved / gemm,
            "parameters": mode.count_parameters(run.policy.model)}


def choices(flag: str) -> list[bool]:
    return {"off": [False], "on": [True], "both": [False, True]}[flag]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--presets", default="small,paper")
    p.add_argument("--obs", default="state,images")
    p.add_argument("--workers", default="0,2")
    p.add_argument("--warm", type=int, default=2, help="steps not timed")
    p.add_argument("--steps", type=int, default=5, help="timed steps per case")
    p.add_argument("--bf16", default="off", choices=["off", "on", "both"],
                   help="bf16 autocast of the CPU rows (CUDA rows use it always)")
    p.add_argument("--compile", default="off", choices=["off", "on", "both"],
                   help="TrainConfig.compile (torch.compile of the denoiser)")
    p.add_argument("--out", default=str(Path(__file__).parent / "results" / "train.json"))
    args = p.parse_args(argv)
    devices = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        files = {"state": write_data(Path(tmp) / "state.hdf5", []),
                 "images": write_data(Path(tmp) / "images.hdf5", ["corner", "gripperPOV"])}
        for device in devices:
            for preset in args.presets.split(","):
                for obs in args.obs.split(","):
                    for workers, bf16, compiled in itertools.product(
                            (int(w) for w in args.workers.split(",")),
                            [True] if device == "cuda" else choices(args.bf16),
                            choices(args.compile)):
                        cams = ["corner", "gripperPOV"] if obs == "images" else []
                        row = measure(files[obs], preset, cams, device, workers, args.warm,
                                      args.steps, bf16, compiled)
                        rows.append(row)
                        print(f"{device:4s} {preset:5s} {row['obs']:16s} workers {workers} "
                              f"bf16 {bf16:d} compile {compiled:d}: {row['steps_per_s']:.2f} "
                              f"steps/s, {row['samples_per_s']:.1f} samples/s (batch "
                              f"{row['batch_size']}), {row['achieved_GFLOPs']:.1f} GFLOP/s = "
                              f"{row['fraction_of_gemm']:.2f} of GEMM", flush=True)
    result = {"machine": {"cpu": cpu_info(), "torch": torch.__version__,
                          "cuda": torch.cuda.get_device_name(0) if torch.cuda.is_available()
                          else None, "python": sys.version.split()[0]},
              "args": vars(args), "rows": rows}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
