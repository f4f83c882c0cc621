"""mode.AsyncPolicy in Meta-World: MT10 success of trained MoDE checkpoints with each way chunks
meet, and the control-step latency with and without the background thread at a robot's pace.

  python experiments/async_eval.py success --runs experiments/runs/mode_seed{0,1,2}
  python experiments/async_eval.py latency --runs experiments/runs/mode_seed0 --out \
      experiments/results/async_latency.json
  python experiments/report.py --only async    # -> the asynchronous-inference table of RESULTS.md

success: the held-out episodes of experiments/cached_eval.py (same layouts, same noise per
episode), through compile_cached fp32, synchronous (the run's n_action_steps = chunk) and
through AsyncPolicy with lead 2 and horizon 6 (a chunk takes over 2 control steps after the
observation it was computed from, on_late="wait" so the figures do not depend on the machine's
speed) joined by switch, ensemble and blend (overlap 2), plus lead 0 at horizon 6 (synchronous
at the same horizon: the control for the effect of the 2-step delay). -> <run>/async_eval.json

latency: paced rollouts (control_hz) of the trained run's size and of the paper preset (weights
of the same architecture untrained: the cost of a chunk does not depend on what was learnt), in
one worker process, synchronous vs AsyncPolicy(lead, on_late="continue"); the p50 / p99 of the
time select_action takes, over every control step. -> --out (JSON with the CPU)
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

from common import check_episodes, git_commit

from mode.eval import evaluate

ASYNC = {"lead": 2, "n_action_steps": 6, "on_late": "wait"}
VARIANTS = {"sync": None,
            "sync_h6": {"lead": 0, "n_action_steps": 6, "on_late": "wait", "join": "switch"},
            "switch": {**ASYNC, "join": "switch"},
            "ensemble": {**ASYNC, "join": "ensemble", "ensemble_decay": 0.01},
            "blend": {**ASYNC, "join": "blend", "overlap": 2}}


def success(runs: list[str], workers: int) -> None:
    for run in runs:
        run_dir = Path(run)
        result = json.loads((run_dir / "result.json").read_text())
        n = result["episodes"] // len(result["per_task"])
        rows = {}
        for name, asynchronous in VARIANTS.items():
            info = evaluate(run_dir / "policy", sorted(result["per_task"]), n,
                            seeds=[result["seed"]], out=run_dir / f"eval_async_{name}",
                            workers=workers, compiled=True, asynchronous=asynchronous,
                            progress=False)
            check_episodes(info, f"{run_dir} {name}")
            agg = info["aggregate"]
            rows[name] = {"settings": asynchronous, "success_mean": agg["success_mean"],
                          "episodes": agg["episodes"],
                          "per_task": {t: v["success_mean"] for t, v in info["per_task"].items()}}
            print(f"{run_dir.name} {name:9s} success {agg['success_mean']:.3f}", flush=True)
        summary = {"run": result["run"], "seed": result["seed"], "git": git_commit(),
                   "variants": rows}
        (run_dir / "async_eval.json").write_text(json.dumps(summary, indent=2) + "\n")


def paper_policy(run_dir: Path, directory: Path) -> Path:
    """The trained run's policy with the paper preset's denoiser, untrained, saved."""
    import mode
    from mode.policy.config import PolicyConfig
    trained = mode.MoDEPolicy.from_pretrained(run_dir / "policy")
    cfg = trained.config.to_dict()
    fields = {k: v for k, v in cfg.items() if k not in ("model", "format_version")}
    fields.pop("state_dim"), fields.pop("action_dim")
    new = PolicyConfig.create("paper", state_dim=cfg["state_dim"], action_dim=cfg["action_dim"],
                              chunk=cfg["model"]["action_horizon"], **fields)
    mode.MoDEPolicy(new, trained.stats).save_pretrained(directory)
    return directory


def latency(runs: list[str], out: Path, rates: list[float], episodes: int, lead: int,
            compute: str) -> None:
    from mode.bench import cpu_info
    run_dir = Path(runs[0])
    result = json.loads((run_dir / "result.json").read_text())
    tasks = sorted(result["per_task"])[:2]
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        policies = {"mt10_run": run_dir / "policy",
                    "paper": paper_policy(run_dir, Path(tmp) / "paper")}
        for preset, policy in policies.items():
            for hz in rates:
                for name, asynchronous in (("sync", None),
                                           ("async", {"lead": lead, "on_late": "continue"})):
                    info = evaluate(policy, tasks, episodes // len(tasks), seeds=[0],
                                    workers=1, compiled=True, compute=compute,
                                    weights=compute, asynchronous=asynchronous,
                                    control_hz=hz, progress=False)
                    agg = info["aggregate"]
                    rows.append({"policy": preset, "control_hz": hz, "runner": name,
                                 "async": asynchronous, "episodes": agg["episodes"],
                                 "step_ms_p50": agg["step_ms_p50"],
                                 "step_ms_p99": agg["step_ms_p99"],
                                 "step_ms_mean": agg["step_ms_mean"],
                                 "success_mean": agg["success_mean"]})
                    print(json.dumps(rows[-1]), flush=True)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"cpu": cpu_info(), "git": git_commit(), "compute": compute,
                               "tasks": tasks, "rows": rows}, indent=2) + "\n")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("what", choices=["success", "latency"])
    p.add_argument("--runs", nargs="+", required=True, help="run directories (compare.py)")
    p.add_argument("--workers", type=int, default=2, help="success: simulator processes")
    p.add_argument("--out", type=Path, default=Path("experiments/results/async_latency.json"))
    p.add_argument("--control-hz", type=float, nargs="+", default=[80.0, 10.0],
                   help="latency: control rates (Meta-World simulates 80 Hz)")
    p.add_argument("--episodes", type=int, default=4, help="latency: episodes per setting")
    p.add_argument("--lead", type=int, default=2, help="latency: AsyncPolicy lead")
    p.add_argument("--compute", default="bfloat16", choices=["float32", "bfloat16", "int8"],
                   help="latency: compile_cached precision (weights of the same format)")
    args = p.parse_args(argv)
    if args.what == "success":
        success(args.runs, args.workers)
    else:
        latency(args.runs, args.out, args.control_hz, args.episodes, args.lead, args.compute)
    return 0


if __name__ == "__main__":
    sys.exit(main())
