"""Training curves (the EDM denoising loss, without the load-balancing term) of the runs of
one setup (mean over seeds), to read a miss in docs/RESULTS.md: does one method fit the
demonstrations worse, or only act worse?

  python experiments/curves.py [--setup mt10] [--runs mode,dense_active] [--out docs/curves.png]
  python experiments/curves.py --steps 0 --runs mode,mode_3000steps   # training lengths together
By default the curves come from the committed experiments/results/<run>_curve.json files
(collect_results.py, 50-step windows); --runs-dir reads the runs' history.json instead. Runs
collected before there were curve files contribute their committed mean curve
(experiments/results/legacy_curves.json).
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path

import numpy as np

from collect_results import WINDOW, curve
from common import DEFAULT_STEPS, label

HERE = Path(__file__).parent


def selected(result: dict, setup: str, names: list[str] | None, steps: int) -> bool:
    """Whether a run's summary belongs in the figure: its setup, its name, its training length."""
    trained = result.get("train", {}).get("steps", 1500)
    return (result.get("setup", "mt10") == setup and (not names or label(result) in names)
            and (not steps or trained == steps))


def mean_curves(by: dict[str, list[tuple[int, list[float]]]], window: int) -> dict[str, dict]:
    """name -> {"steps", "loss" (the mean over seeds), "final" (each seed's last point),
    "final_seeds"} from each seed's windowed curve."""
    out = {}
    for name, runs in by.items():
        runs.sort(key=lambda r: r[0])
        n = min(len(c) for _, c in runs)
        stacked = np.stack([np.asarray(c[:n]) for _, c in runs])
        out[name] = {"steps": ((np.arange(n) + 1) * window).tolist(),
                     "loss": stacked.mean(axis=0).tolist(), "final": stacked[:, -1].tolist(),
                     "final_seeds": [seed for seed, _ in runs]}
    return out


def curves(runs: Path, setup: str, names: list[str] | None, window: int,
           steps: int = 1500) -> dict[str, dict]:
    """mean_curves of the runs' history.json (the denoising loss averaged over `window` steps),
    for the runs trained for `steps` (0: any)."""
    by: dict[str, list[tuple[int, list[float]]]] = {}
    for result_file in sorted(runs.glob("**/result.json")):
        result = json.loads(result_file.read_text())
        if selected(result, setup, names, steps):
            history = json.loads((result_file.parent / "history.json").read_text())
            by.setdefault(label(result), []).append((result["seed"], curve(history, window)["mse"]))
    return mean_curves(by, window)


def committed_curves(results: Path, setup: str, names: list[str] | None,
                     steps: int = 1500) -> dict[str, dict]:
    """As curves(), from the committed per-run curves (window WINDOW) and their summaries."""
    by: dict[str, list[tuple[int, list[float]]]] = {}
    for curve_file in sorted(results.glob("*_curve.json")):
        result = json.loads((results / f"{curve_file.stem.removesuffix('_curve')}.json").read_text())
        if selected(result, setup, names, steps):
            by.setdefault(label(result), []).append(
                (result["seed"], json.loads(curve_file.read_text())["mse"]))
    return mean_curves(by, WINDOW)


def merge(kept: dict, new: dict) -> dict:
    """A legacy mean curve (experiments/results/legacy_curves.json: runs whose histories were not
    kept) joined with the committed per-run curves of the label's other seeds, a seed-count-
    weighted mean."""
    old_seeds = kept["final_seeds"]
    if set(old_seeds) & set(new["final_seeds"]):
        raise SystemExit(f"seeds {sorted(set(old_seeds) & set(new['final_seeds']))} have both a "
                         "legacy curve and a committed one")
    a, b = len(old_seeds), len(new["final_seeds"])
    n = min(len(kept["loss"]), len(new["loss"]))
    loss = (np.asarray(kept["loss"][:n]) * a + np.asarray(new["loss"][:n]) * b) / (a + b)
    finals = dict(zip(old_seeds, kept["final"])) | dict(zip(new["final_seeds"], new["final"]))
    return {"steps": kept["steps"][:n], "loss": loss.tolist(),
            "final": [finals[s] for s in sorted(finals)], "final_seeds": sorted(finals)}


def legacy_curves(setup: str) -> dict[str, dict]:
    """The committed mean curves of runs collected before there were per-run curve files:
    experiments/results/legacy_curves.json, a copy of docs/training_curves_*.json as curves.py
    made them from those runs' histories (commit d9d0d63), with the seeds each one covers."""
    path = HERE / "results" / "legacy_curves.json"
    return json.loads(path.read_text()).get(setup, {}) if path.is_file() else {}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--runs-dir", default=None,
                   help="read experiments/runs/**/history.json (default: the committed curves)")
    p.add_argument("--setup", default="mt10")
    p.add_argument("--runs", default="", help="comma-separated run names (default: all)")
    p.add_argument("--window", type=int, default=50)
    p.add_argument("--steps", type=int, default=1500,
                   help="only runs trained for this many steps (0: every length)")
    p.add_argument("--out", default=str(HERE.parent / "docs" / "training_curves_mt10.png"))
    args = p.parse_args(argv)
    names = [n for n in args.runs.split(",") if n]
    if args.runs_dir:
        data = curves(Path(args.runs_dir), args.setup, names, args.window, args.steps)
    else:
        if args.window != WINDOW:
            raise SystemExit(f"the committed curves have a window of {WINDOW} steps")
        data = committed_curves(HERE / "results", args.setup, names, args.steps)
        # Runs collected before there were curve files; a label names its length (run_label).
        for name, c in legacy_curves(args.setup).items():
            match = re.fullmatch(r".*_(\d+)steps", name)
            trained = int(match[1]) if match else DEFAULT_STEPS
            if (names and name not in names) or (args.steps and trained != args.steps):
                continue
            data[name] = c if name not in data else merge(c, data[name])
    if not data:
        print(f"no runs of setup {args.setup} in {args.runs_dir or 'experiments/results'}",
              file=sys.stderr)
        return 1
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(7, 4))
    for i, (name, c) in enumerate(sorted(data.items())):
        # tab20 keeps the 13 MT10 runs apart (the default cycle repeats after 10 colours).
        ax.plot(c["steps"], c["loss"], color=plt.get_cmap("tab20")(i % 20),
                linestyle="-" if i % 2 == 0 else "--", label=f"{name} ({len(c['final'])} seed(s))")
    ax.set_yscale("log")
    ax.set_xlabel("optimizer step")
    ax.set_ylabel(f"denoising loss (mean of {args.window} steps)")
    ax.set_title(f"{args.setup}: EDM denoising loss")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(args.out, dpi=110)
    Path(args.out).with_suffix(".json").write_text(json.dumps(data, indent=1) + "\n")
    print(f"wrote {args.out}")
    for name, c in sorted(data.items()):
        print(f"{name:20s} final loss per seed {[round(v, 4) for v in c['final']]}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
