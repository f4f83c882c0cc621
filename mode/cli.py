"""The `mode` command line: collect, train, eval, bench, demo, info."""

from __future__ import annotations

import argparse
import json
import sys

PENDING = {
    "collect": "Meta-World demonstration collection",
    "train": "training on HDF5 demonstrations",
    "eval": "simulation evaluation",
    "bench": "inference benchmarks",
    "demo": "the end-to-end demo (collect, train, evaluate)",
}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="mode", description="MoDE diffusion policies")
    sub = parser.add_subparsers(dest="command", required=True)
    sub.add_parser("info", help="print the native build and the installed version")
    for name, what in PENDING.items():
        sub.add_parser(name, help=f"{what} (not built yet)")
    args, rest = parser.parse_known_args(argv)

    if args.command == "info":
        import mode

        print(json.dumps({"version": mode.__version__, **mode.build_info()}, indent=2))
        return 0
    print(f"mode {args.command}: {PENDING[args.command]} is not built yet in this version of "
          f"mode-policy. Available now: the MoDE denoiser, EDM and the DDIM sampler from Python "
          f"(see README.md), and `mode info`.", file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main())
