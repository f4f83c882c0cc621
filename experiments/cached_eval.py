"""One trained MoDE checkpoint evaluated through PyTorch eval mode and every compile_cached path
(fp32; bf16 and int8 weights; bf16 and int8 W8A8 compute), on the same held-out layouts with the
same sampler noise per episode, plus the action error of each path against fp32.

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

# path: (compiled, weights, compute)
PATHS = {"pytorch": (False, "float32", "float32"), "cached_fp32": (True, "float32", "float32"),
         "cached_bf16": (True, "bfloat16", "float32"), "cached_int8": (True, "int8", "float32"),
         "cached_bf16_compute": (True, "bfloat16", "bfloat16"),
         "cached_int8_compute": (True, "int8", "int8")}


def outcomes(info: dict) -> dict[tuple[str, int, int], bool]:
    return {(e["task"], e["seed"], e["episode"]): bool(e["success"]) for e in info["episodes"]}


def evaluate_path(run_dir: Path, path: str, result: dict, workers: int) -> dict:
    compiled, weights, compute = PATHS[path]
    n = result["episodes"] // len(result["per_task"])
    previous = run_dir / "eval" / "eval_info.json"
    if path == "cached_fp32" and previous.is_file():
        info = json.loads(previous.read_text())
        if info["compiled"] and info["dtype"] == weights and \
                info.get("compute", "float32") == compute and info["episodes_per_task"] == n:
            return info
    info = evaluate(run_dir / "policy", sorted(result["per_task"]), n, seeds=[result["seed"]],
                    out=run_dir / f"eval_{path}", workers=workers, compiled=compiled,
                    weights=weights, compute=compute, progress=False)
    check_episodes(info, f"{run_dir} {path}")
    return info


def action_errors(run_dir: Path, tasks: list[str], layouts: int = 5) -> dict[str, dict]:
    """Per path: mean and max |action - fp32 action| (environment units) over the chunks of the
    first observation of `layouts` held-out layouts per task, with the same noise."""
    import torch

    from mode import MoDEPolicy, compile_cached
    from mode.envs.metaworld import MetaWorldTask, policy_obs
    from mode.eval import eval_seed
    policy = MoDEPolicy.from_pretrained(run_dir / "policy")
    agents = {p: compile_cached(policy, weights=w, compute=c) for p, (compiled, w, c) in
              PATHS.items() if compiled}
    errs: dict[str, list[float]] = {p: [] for p in agents}
    worst = {p: 0.0 for p in agents}
    for task in tasks:
        env = MetaWorldTask(task)
        for k in range(layouts):
            obs = policy_obs(env.reset(eval_seed(0, task, k)), env.instruction)
            noise = torch.randn(1, policy.config.model.action_horizon, policy.config.action_dim,
                                generator=torch.Generator().manual_seed(k))
            ref = agents["cached_fp32"].predict_action_chunk(obs, noise=noise)
            for p, agent in agents.items():
                d = (agent.predict_action_chunk(obs, noise=noise) - ref).abs()
                errs[p].append(float(d.mean()))
                worst[p] = max(worst[p], float(d.max()))
        env.close()
    return {p: {"mean_abs": sum(v) / len(v), "max_abs": worst[p]} for p, v in errs.items()}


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
        for path, err in action_errors(run_dir, sorted(result["per_task"])).items():
            summary["paths"][path]["action_err_vs_fp32"] = err
        fp32 = summary["paths"]["cached_fp32"]["success_mean"]
        for path, row in summary["paths"].items():
            row["success_minus_fp32"] = row["success_mean"] - fp32
        (run_dir / "cached_eval.json").write_text(json.dumps(summary, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
