"""The scripted LIBERO experts on every task's official initial states, committed for the report.

  python experiments/libero_expert.py --suite libero_object [--episodes 50] [--workers 2]
  python experiments/report.py --only libero_expert      # -> the expert table of RESULTS.md
Needs `pip install ".[libero]"`. Writes experiments/results/<suite>_expert_r<n>_eval.json (the
eval_info.json summary, no episode list; n: the script's revision, mode.envs.libero_expert.
REVISION) and <suite>_expert_r<n>_episodes.jsonl.gz (one line per episode); the raw eval folder
goes to experiments/runs/libero/<suite>_expert_r<n>/. Each revision's rows stay in the table.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from collect_results import episodes_jsonl_gz
from common import git_commit
from mode.envs.libero_expert import REVISION
from mode.eval.libero import evaluate_libero

HERE = Path(__file__).parent


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--suite", default="libero_object")
    p.add_argument("--episodes", type=int, default=50, help="official initial states per task")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--tasks", default="", help="comma-separated task indices (default: all)")
    args = p.parse_args(argv)
    tasks = [int(t) for t in args.tasks.split(",") if t] or None
    name = f"{args.suite}_expert_r{REVISION}"
    out = HERE / "runs" / "libero" / name
    info = evaluate_libero(None, args.suite, args.episodes, seeds=[0], out=out,
                           workers=args.workers, task_indices=tasks)
    keep = HERE / "results"
    summary = {k: v for k, v in info.items() if k not in ("episodes", "plot")}
    summary["git"] = git_commit()
    (keep / f"{name}_eval.json").write_text(
        json.dumps(summary, indent=1) + "\n")
    (keep / f"{name}_episodes.jsonl.gz").write_bytes(episodes_jsonl_gz(info))
    for task, t in info["per_task"].items():
        print(f"{task:<70} {t['success_mean']:.2f} ({t['episodes']} episodes)")
    print(f"{args.suite}: {info['aggregate']['success_mean']:.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
