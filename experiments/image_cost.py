"""What an image-observation run costs on this machine: the measurements behind the size of the
image experiment in docs/RESULTS.md (two 128x128 cameras, FiLM-ResNet-18 per camera).

  python experiments/image_cost.py [--demos 5] [--steps 10] [--batch 32]

Collects a few demonstrations of the `images` setup of experiments/compare.py (timing the
collection per demonstration, rendering included), trains MoDE and the dense twin for a few
steps at the given batch (timing the steady-state step), and times the replan of the briefly
trained policy in simulation through PyTorch and compile_cached (the image encoders run once
per replan in both). Writes experiments/runs/images/image_cost.json with the projection of a
run's wall time at the step count of the state experiments.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import torch

from common import MODEL, SETUPS, git_commit, prepare
from mode.envs.collect import collect_metaworld
from mode.eval import evaluate
from mode.train import Trainer


def time_training(name: str, data: Path, out: Path, steps: int, batch: int) -> dict:
    warm = 2
    # One step more than is run, so that neither a checkpoint nor the export is timed.
    train = {"steps": warm + steps + 1, "batch_size": batch, "ckpt_every": 10_000,
             "progress": False}
    run = prepare(name, "images", data, out / name, train)
    trainer = Trainer(run.policy, run.dataset, run.train_config, out / name)
    trainer.fit(stop_at=warm)                  # first steps pay for allocation and warm-up
    t0 = time.perf_counter()
    trainer.fit(stop_at=warm + steps)
    step_s = (time.perf_counter() - t0) / steps
    trainer.export()
    return {"step_s": step_s, "samples_per_s": batch / step_s, "batch": batch,
            "policy": str(out / name / "policy")}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--demos", type=int, default=5)
    p.add_argument("--steps", type=int, default=10)
    p.add_argument("--batch", type=int, default=32)
    p.add_argument("--project-steps", type=int, default=1500)
    p.add_argument("--out", default=str(Path(__file__).parent / "runs" / "images" / "cost"))
    args = p.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    tasks, cameras = SETUPS["images"].tasks, SETUPS["images"].cameras
    data = out / f"images_{args.demos}.hdf5"
    t0 = time.perf_counter()
    report = collect_metaworld(tasks, args.demos, data, cameras=cameras, workers=2,
                               progress=False)
    collect_s = time.perf_counter() - t0
    result = {"tasks": tasks, "cameras": cameras, "image_size": 128, "torch_threads":
              torch.get_num_threads(), "git": git_commit(), "model": MODEL,
              "collect_s_per_demo": collect_s / (args.demos * len(tasks)),
              "collect_report": report, "runs": {}}
    for name in ("mode", "dense_active"):
        timing = time_training(name, data, out, args.steps, args.batch)
        timing["projected_train_h"] = timing["step_s"] * args.project_steps / 3600
        for path, compiled in (("pytorch", False), ("cached_fp32", True)):
            if name != "mode" and compiled:
                continue
            info = evaluate(timing["policy"], tasks, 1, seeds=[0], workers=1,
                            compiled=compiled, progress=False)
            timing[f"replan_ms_{path}"] = info["aggregate"]["replan_ms_median"]
            timing[f"episode_s_{path}"] = info["aggregate"]["wall_s"] / len(tasks)
        result["runs"][name] = timing
        print(name, json.dumps(timing), flush=True)
    (out.parent / "image_cost.json").write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {out.parent / 'image_cost.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
