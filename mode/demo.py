"""`mode demo`: the main job end to end on an embedded default, sized for a 2-core CPU.

1. collect Meta-World MT10 demonstrations from the scripted experts (state observations);
2. train a small MoDE policy (instruction-conditioned, noise-routed experts) for a fixed number
   of steps (DEFAULT_STEPS), so that its success is the same on every CPU up to noise; a few
   probe steps measure this CPU's speed first and the expected time is printed;
3. evaluate the EMA policy through compile_cached on held-out layouts;
4. time predict_action_chunk of the PyTorch policy against compile_cached on one observation;
5. print the per-task success table and how to scale the run up.
"""

from __future__ import annotations

import json
import statistics
import time
from pathlib import Path
from typing import Any

DEFAULT_MODEL = {"embed_dim": 128, "n_layers": 4, "n_heads": 4, "attn_dropout": 0.0,
                 "resid_dropout": 0.0, "mlp_dropout": 0.0}
# 1500 steps: about 10 minutes of training on a 2-core AVX2 EPYC (0.39 s per step), 7 on the
# AMX Xeon; with collection and evaluation the whole demo takes 10-15 minutes on 2 cores.
DEFAULT_STEPS = 1500
DEFAULT_TRAIN = {"batch_size": 128, "lr": 3e-4, "warmup_frac": 0.05, "hold_frac": 0.15,
                 "ema_max": 0.999, "ckpt_every": 200, "log_every": 20}


def measure_rate(run: Any, probe_steps: int = 8) -> float:
    """Training steps per second on this CPU, from a few probe steps (on a copy of the policy)."""
    import copy
    import tempfile

    from .train import Trainer, TrainConfig
    probe_cfg = TrainConfig(**{**run.resolved["train"], "steps": probe_steps, "ema": False,
                               "progress": False, "ckpt_every": 10 ** 9})
    with tempfile.TemporaryDirectory() as tmp:
        trainer = Trainer(copy.deepcopy(run.policy), run.dataset, probe_cfg, tmp)
        trainer.fit(stop_at=2)                          # warm-up (allocator, first-call costs)
        t0 = time.perf_counter()
        trainer.fit(stop_at=probe_steps)
        return (probe_steps - 2) / (time.perf_counter() - t0)


def chunk_latency(policy: Any, fast: Any, obs: dict[str, Any], repeats: int = 20
                  ) -> dict[str, float]:
    """Median predict_action_chunk latency (ms) of the PyTorch policy and of compile_cached."""
    import torch
    out = {}
    for name, agent in (("pytorch_ms", policy), ("compile_cached_ms", fast)):
        noise = torch.randn(1, policy.config.model.action_horizon, policy.config.action_dim)
        agent.predict_action_chunk(obs, noise=noise)
        times = []
        for _ in range(repeats):
            t = time.perf_counter()
            agent.predict_action_chunk(obs, noise=noise)
            times.append(1e3 * (time.perf_counter() - t))
        out[name] = statistics.median(times)
    out["speedup"] = out["pytorch_ms"] / out["compile_cached_ms"]
    return out


def run_demo(out: str | Path = "mode-demo", tasks: str = "mt10", demos_per_task: int = 25,
             train_steps: int = DEFAULT_STEPS, eval_episodes: int = 5,
             eval_seeds: tuple[int, ...] = (0,),
             workers: int = 2, fresh: bool = False) -> dict[str, Any]:
    from . import __version__
    from .inference import compile_cached
    from .inference.native import cpu_info
    from .envs.collect import collect_metaworld
    from .envs.metaworld import MetaWorldTask, policy_obs, resolve_tasks
    from .eval import evaluate, format_table
    from .policy import MoDEPolicy
    from .train import Trainer, TrainConfig, prepare_run

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    names = resolve_tasks(tasks)
    t_start = time.perf_counter()
    timings: dict[str, float] = {}

    data = out / "demos.hdf5"
    print(f"[1/4] collecting {demos_per_task} expert demonstrations per task for {len(names)} "
          f"Meta-World tasks -> {data}")
    t = time.perf_counter()
    if data.is_file() and not fresh:
        collected = json.loads(Path(str(data) + ".json").read_text()) \
            if Path(str(data) + ".json").is_file() else {"episodes": "?"}
        print(f"      reusing {data} ({collected['episodes']} episodes; --fresh to recollect)")
    else:
        collected = collect_metaworld(names, demos_per_task, data, workers=workers)
        print(f"      {collected['episodes']} episodes, expert success rate "
              f"{collected['expert_success_rate']:.3f}")
    timings["collect_s"] = time.perf_counter() - t

    t = time.perf_counter()
    run_dir = out / "run"
    run = prepare_run(data, run_dir, preset="small", state_key="state",
                      overrides={**DEFAULT_MODEL, **DEFAULT_TRAIN})
    if train_steps < 1:
        raise ValueError(f"train_steps={train_steps}: must be >= 1")
    steps = train_steps
    rate = measure_rate(run)
    expected_min = steps / rate / 60
    run.train_config = TrainConfig(**{**run.resolved["train"], "steps": steps})
    params = run.resolved["parameters"]
    trainer = Trainer(run.policy, run.dataset, run.train_config, run_dir)
    # The probe steps ran eager; a compiled run (TrainConfig.compile="auto") spends about 40 s
    # compiling, then steps faster, so the estimate stays an upper bound where compile helps.
    how = "torch.compile'd, so it may finish sooner" if trainer.compiled else "eager"
    print(f"[2/4] training a small MoDE ({params['total'] / 1e6:.2f}M parameters, "
          f"{params['active'] / 1e6:.2f}M active) for {steps} steps, batch "
          f"{run.train_config.batch_size}: expect about {expected_min:.1f} min on this CPU "
          f"({rate:.2f} eager steps/s measured; {how}) -> {run_dir}", flush=True)
    history = trainer.fit()
    timings["train_s"] = time.perf_counter() - t
    print(f"      final loss {history[-1]['loss']:.4f} (first {history[0]['loss']:.4f})")

    t = time.perf_counter()
    print(f"[3/4] evaluating through compile_cached: {eval_episodes} held-out layouts per task, "
          f"seeds {list(eval_seeds)}")
    info = evaluate(run_dir / "policy", names, eval_episodes, eval_seeds, out=out / "eval",
                    workers=workers, compiled=True)
    timings["eval_s"] = time.perf_counter() - t

    print("[4/4] timing predict_action_chunk: PyTorch policy vs compile_cached (batch 1)")
    policy = MoDEPolicy.from_pretrained(run_dir / "policy")
    fast = compile_cached(policy)
    env = MetaWorldTask(names[0])
    obs = policy_obs(env.reset(0), env.instruction)
    env.close()
    speed = chunk_latency(policy, fast, obs)
    speed["compile_cached_precision"] = fast.fast.compute        # precision="auto"'s choice
    speed["compile_cached_deviation"] = fast.fast.choice.deviation if fast.fast.choice else 0.0
    timings["total_s"] = time.perf_counter() - t_start

    print()
    print(format_table(info))
    print()
    print(f"predict_action_chunk, batch 1, {policy.config.steps} DDIM steps: PyTorch "
          f"{speed['pytorch_ms']:.2f} ms, compile_cached {speed['compile_cached_ms']:.2f} ms "
          f"({speed['speedup']:.1f}x faster; precision='auto' chose "
          f"{speed['compile_cached_precision']}, deviation "
          f"{speed['compile_cached_deviation']:.1e} from float32 on its probe)")
    print(f"wall time: collect {timings['collect_s']:.0f} s, train {timings['train_s']:.0f} s, "
          f"evaluate {timings['eval_s']:.0f} s, total {timings['total_s']:.0f} s")
    print(f"results: {out / 'eval' / 'eval_info.json'}, {out / 'eval' / 'success.png'}")
    print("to scale up: mode collect metaworld --tasks mt10 --episodes 50 --out mt10.hdf5; "
          "mode train --data mt10.hdf5 --out runs/mt10 steps=20000 embed_dim=256; "
          "mode eval --policy runs/mt10/policy --benchmark metaworld-mt10 "
          "--episodes-per-task 50 --seeds 0 1 2 --compiled")
    summary = {"format": "mode-demo/1", "version": __version__, "commit": git_commit(),
               "cpu": cpu_info(), "collect": collected, "train_steps": steps,
               "train_steps_done": len(history), "expected_train_minutes": expected_min,
               "train_compiled": trainer.compiled,
               "train_minutes": timings["train_s"] / 60, "final_loss": history[-1]["loss"],
               "success_mean": info["aggregate"]["success_mean"],
               "episodes": info["aggregate"]["episodes"],
               "episodes_per_task": eval_episodes, "eval_seeds": list(eval_seeds),
               "per_task": {k: v["success_mean"] for k, v in info["per_task"].items()},
               "latency": speed, "timings": timings, "parameters": params}
    (out / "demo_summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary


def git_commit() -> str | None:
    """The commit of the working directory's checkout when the demo runs inside one, with
    "-dirty" when its tracked files differ from that commit."""
    import subprocess
    try:
        head = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True,
                              timeout=10)
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.TimeoutExpired):
        return None
    if head.returncode != 0:
        return None
    return head.stdout.strip() + ("-dirty" if dirty.stdout.strip() else "")
