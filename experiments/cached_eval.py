"""One trained MoDE checkpoint evaluated three ways: PyTorch eval mode, compile_cached fp32 and
compile_cached bf16, on the same held-out layouts with the same sampler noise per episode.

  python experiments/cached_eval.py --runs experiments/runs/mode_seed0 [more run dirs]
  python experiments/report.py            # -> the cached-inference table of docs/RESULTS.md

Each run directory is one written by experiments/compare.py (it holds policy/ and result.json);
its success, per-episode agreement with the PyTorch path and control-loop latency per path go to
<run>/cached_eval.json. The compiled fp32 evaluation that compare.py already ran (<run>/eval)
is reused when it used the same episodes.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from common import cacheable, check_episodes
from mode.eval import evaluate

PATHS = {"pytorch": (False, "float32"), "cached_fp32": (True, "float32"),
         "cached_bf16": (True, "bfloat16")}


def outcomes(info: dict) -> dict[tuple[str, int, int], bool]:
    return {(e["task"], e["seed"], e["episode"]): bool(e["success"]) for e in info["episodes"]}


def evaluate_path(run_dir: Path, path: str, result: dict, workers: int) -> dict:
    compiled, dtype = PATHS[path]
    n = result["episodes"] // len(result["per_task"])
    previous = run_dir / "eval" / "eval_info.json"
    if path == "cached_fp32" and previous.is_file():
        info = json.loads(previous.read_text())
        if info["compiled"] and info["dtype"] == dtype and info["episodes_per_task"] == n:
            return info
    info = evaluate(run_dir / "policy", sorted(result["per_task"]), n, seeds=[result["seed"]],
                    out=run_dir / f"eval_{path}", workers=workers, compiled=compiled,
                    dtype=dtype, progress=False)
    check_episodes(info, f"{run_dir} {path}")
    return info


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--runs", nargs="+", required=True, help="run directories")
    p.add_argument("--workers", type=int, default=2)
    args = p.parse_args(argv)
    for run in args.runs:
        run_dir = Path(run)
        result_file = run_dir / "result.json"
        if not result_file.is_file():
            p.error(f"{run_dir}: no result.json (train it with experiments/compare.py first)")
        result = json.loads(result_file.read_text())
        if not cacheable(result["architecture"], result["overrides"]):
            p.error(f"{run_dir}: only noise-routed MoDE runs can be cached")
        infos = {path: evaluate_path(run_dir, path, result, args.workers) for path in PATHS}
        reference = outcomes(infos["pytorch"])
        summary = {"run": result["run"], "seed": result["seed"],
                   "setup": result.get("setup", "mt10"), "git": result["git"], "paths": {}}
        for path, info in infos.items():
            agg, same = info["aggregate"], outcomes(info)
            summary["paths"][path] = {
                "success_mean": agg["success_mean"], "episodes": agg["episodes"],
                "agree_with_pytorch": sum(same[k] == v for k, v in reference.items())
                / len(reference),
                "replan_ms_median": agg["replan_ms_median"], "replan_ms_p95": agg["replan_ms_p95"],
                "step_ms_mean": agg["step_ms_mean"], "wall_s": agg["wall_s"]}
            print(f"{run_dir.name} {path:12s} success {agg['success_mean']:.3f} "
                  f"replan {agg['replan_ms_median']:.1f} ms", flush=True)
        (run_dir / "cached_eval.json").write_text(json.dumps(summary, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
