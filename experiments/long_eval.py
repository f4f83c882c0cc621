"""Trained comparison checkpoints evaluated again on more held-out layouts per task.

  python experiments/long_eval.py --runs mode,dense_active --seeds 0 1 2 [--episodes 50]
  python experiments/report.py            # -> the "more episodes" table of docs/RESULTS.md

compare.py evaluates each run on 20 layouts per task; this re-evaluates the same checkpoint
(<out>/<run>_seed<k>/policy) on `--episodes` layouts per task, through the same path
compare.py used (compile_cached where the model is cacheable, PyTorch otherwise). Layout k of a
task depends only on (seed, task, k), so the first 20 layouts are those of the 20-episode
evaluation. The summary goes to <run>/long_eval_<episodes>.json; a run that already has it is
skipped.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from common import (DEFAULT_STEPS, RUNS, SETUPS, cacheable, check_episodes, evaluate_setup,
                    git_commit, run_label, setup_dir)


def long_eval(run_dir: Path, episodes: int, workers: int) -> dict:
    result = json.loads((run_dir / "result.json").read_text())
    compiled = cacheable(result["architecture"], result["overrides"])
    t0 = time.perf_counter()
    info = evaluate_setup(result.get("setup", "mt10"), run_dir / "policy",
                          sorted(result["per_task"]), episodes, result["seed"],
                          run_dir / f"eval_{episodes}", workers, compiled)
    check_episodes(info, str(run_dir))
    agg = info["aggregate"]
    return {"run": result["run"], "label": result.get("label", result["run"]),
            "seed": result["seed"], "setup": result.get("setup", "mt10"),
            "episodes_per_task": episodes, "episodes": agg["episodes"],
            "success_mean": agg["success_mean"],
            "per_task": {t: v["success_mean"] for t, v in info["per_task"].items()},
            "success_mean_20": result["success_mean"], "compiled_eval": compiled,
            "replan_ms_median": agg["replan_ms_median"],
            "eval_wall_s": time.perf_counter() - t0,
            "git_checkpoint": result["git"], "git": git_commit(), "machine": info["machine"]}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--setup", default="mt10", choices=sorted(SETUPS))
    p.add_argument("--runs", default="mode,dense_active", help=f"comma-separated, from {sorted(RUNS)}")
    p.add_argument("--seeds", type=int, nargs="+", default=[0])
    p.add_argument("--episodes", type=int, default=50)
    p.add_argument("--steps", type=int, default=DEFAULT_STEPS,
                   help="evaluate the runs compare.py trained with this --steps")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--out", default=None, help="default: experiments/runs[/<setup>]")
    args = p.parse_args(argv)
    out = setup_dir(args.setup, args.out)
    for seed in args.seeds:
        for name in args.runs.split(","):
            run_dir = out / f"{run_label(name, args.steps)}_seed{seed}"
            if not (run_dir / "result.json").is_file():
                p.error(f"{run_dir}: no result.json (train it with experiments/compare.py first)")
            target = run_dir / f"long_eval_{args.episodes}.json"
            if not target.is_file():
                summary = long_eval(run_dir, args.episodes, args.workers)
                target.write_text(json.dumps(summary, indent=2) + "\n")
            summary = json.loads(target.read_text())
            print(f"{name:20s} seed {seed}: success {summary['success_mean']:.3f} over "
                  f"{summary['episodes']} episodes (20 per task: {summary['success_mean_20']:.3f})",
                  flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
