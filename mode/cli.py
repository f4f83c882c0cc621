"""The `mode` command line: info, train, and (not built yet) collect, eval, bench, demo."""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any

PENDING = {
    "collect": "Meta-World demonstration collection",
    "eval": "simulation evaluation",
    "demo": "the end-to-end demo (collect, train, evaluate)",
}


def parse_overrides(pairs: list[str]) -> dict[str, Any]:
    """key=value pairs; values parsed as JSON when they parse (numbers, booleans), else strings."""
    out: dict[str, Any] = {}
    for pair in pairs:
        if "=" not in pair:
            raise SystemExit(f"mode train: override {pair!r} is not key=value")
        key, value = pair.split("=", 1)
        try:
            out[key] = json.loads(value)
        except json.JSONDecodeError:
            out[key] = value
    return out


def cmd_train(args: argparse.Namespace) -> int:
    from dataclasses import fields

    import mode
    from mode.train import Trainer, TrainConfig

    overrides = parse_overrides(args.overrides)
    train_keys = {f.name for f in fields(TrainConfig)}
    policy_keys = {f.name for f in fields(mode.PolicyConfig)} - {"model", "state_dim",
                                                                  "action_dim"}
    model_keys = {f.name for f in fields(mode.MoDEConfig)}
    unknown = sorted(set(overrides) - train_keys - policy_keys - model_keys)
    if unknown:
        raise SystemExit(f"mode train: unknown override(s) {unknown}")
    if len(args.data) != 1:
        raise SystemExit("mode train: dataset mixtures are not supported yet; pass one --data")
    cameras = [c for c in args.cameras.split(",") if c]
    obs_keys = ([args.state_key] if args.state_key else []) + [f"{c}_image" for c in cameras]
    dataset = mode.DemoDataset(args.data[0], obs_keys, chunk=args.chunk,
                               goal_key=args.state_key if args.goal == "state" else None)
    stats = mode.NormStats.compute(dataset, [args.state_key] if args.state_key else [])
    policy_fields = {k: v for k, v in overrides.items() if k in policy_keys}
    policy_fields.setdefault("task_vocab", sorted(set(dataset.instructions.values())))
    state_dim = dataset.obs_shapes[args.state_key][0] if args.state_key else 0
    config = mode.PolicyConfig.create(
        args.preset, state_dim=state_dim, action_dim=dataset.action_dim, chunk=args.chunk,
        state_key=args.state_key or None, cameras=cameras, goal=args.goal,
        model_overrides={k: v for k, v in overrides.items() if k in model_keys}, **policy_fields)
    train_cfg = TrainConfig(**{k: v for k, v in overrides.items() if k in train_keys})
    import torch
    torch.manual_seed(train_cfg.seed)          # the same seed gives the same initial weights
    policy = mode.MoDEPolicy(config, stats)
    resolved = {"policy": config.to_dict(), "train": train_cfg.__dict__,
                "data": args.data[0], "windows": len(dataset),
                "parameters": mode.count_parameters(policy.model)}
    print(json.dumps(resolved, indent=2))
    from pathlib import Path
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "resolved_config.json").write_text(json.dumps(resolved, indent=2) + "\n")
    history = Trainer(policy, dataset, train_cfg, out).fit(resume=args.resume)
    print(f"trained {history[-1]['step'] if history else 0} steps; final loss "
          f"{history[-1]['loss']:.4f}; policy (EMA weights) in {out / 'policy'}")
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="mode", description="MoDE diffusion policies")
    sub = parser.add_subparsers(dest="command", required=True)
    sub.add_parser("info", help="print the native build and the installed version")
    train = sub.add_parser("train", help="train a MoDE policy on HDF5 demonstrations")
    train.add_argument("--data", action="append", required=True,
                       help="robomimic/LIBERO-layout HDF5 file")
    train.add_argument("--out", required=True, help="run directory (checkpoints, policy/)")
    train.add_argument("--preset", default="small", choices=["small", "paper"])
    train.add_argument("--state-key", default="state", help="obs key of the state ('' for none)")
    train.add_argument("--cameras", default="", help="comma-separated camera names")
    train.add_argument("--goal", default="task", choices=["task", "state"])
    train.add_argument("--chunk", type=int, default=10)
    train.add_argument("--resume", action="store_true", help="continue from the latest checkpoint")
    train.add_argument("overrides", nargs="*", help="key=value for TrainConfig, PolicyConfig or "
                                                    "MoDEConfig fields (steps=2000 embed_dim=128)")
    for name, what in PENDING.items():
        sub.add_parser(name, help=f"{what} (not built yet)")
    sub.add_parser("bench", help="inference benchmarks (runs bench/bench_inference.py)")
    args = parser.parse_args(argv)

    if args.command == "info":
        import mode

        print(json.dumps({"version": mode.__version__, **mode.build_info(),
                          "kernel_isa": mode.kernels.kernel_isa()}, indent=2))
        return 0
    if args.command == "train":
        return cmd_train(args)
    if args.command == "bench":
        print("mode bench: run `python bench/bench_inference.py` from a source checkout "
              "(see bench/README.md)", file=sys.stderr)
        return 2
    print(f"mode {args.command}: {PENDING[args.command]} is not built yet in this version of "
          f"mode-policy. Available now: `mode train`, `mode info`, and the Python API "
          f"(see README.md).", file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main())
