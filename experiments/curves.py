"""Training curves (the EDM denoising loss, without the load-balancing term) of the runs of
one setup (mean over seeds), to read a miss in docs/RESULTS.md: does one method fit the
demonstrations worse, or only act worse?

  python experiments/curves.py [--setup mt10] [--runs mode,dense_active] [--out docs/curves.png]
  python experiments/curves.py --steps 0 --runs mode,mode_3000steps   # training lengths together
By default the curves come from the committed experiments/results/<run>_curve.json files
(collect_results.py, 50-step windows); --runs-dir reads the runs' history.json instead. A run
collected before there were curve files keeps the mean curve of the figure's committed JSON.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from common import label

HERE = Path(__file__).parent


def curves(runs: Path, setup: str, names: list[str] | None, window: int,
           steps: int = 1500) -> dict[str, dict]:
    """name -> {"steps": [S], "loss": [S] mean over seeds of the loss averaged over `window`
    steps, "final": the last window's mean per seed}, for the runs trained for `steps` (0: any)."""
    by: dict[str, list[np.ndarray]] = {}
    for result_file in sorted(runs.glob("**/result.json")):
        result = json.loads(result_file.read_text())
        name = label(result)                              # <run>_<steps>steps when not 1500
        trained = result.get("train", {}).get("steps", 1500)
        if (result.get("setup", "mt10") != setup or (names and name not in names)
                or (steps and trained != steps)):
            continue
        history = json.loads((result_file.parent / "history.json").read_text())
        loss = np.array([h["mse"] for h in history])      # without the load-balancing term
        n = len(loss) // window * window
        by.setdefault(name, []).append(loss[:n].reshape(-1, window).mean(axis=1))
    out = {}
    for name, seeds in by.items():
        n = min(len(s) for s in seeds)
        stacked = np.stack([s[:n] for s in seeds])
        out[name] = {"steps": ((np.arange(n) + 1) * window).tolist(),
                     "loss": stacked.mean(axis=0).tolist(),
                     "final": stacked[:, -1].tolist()}
    return out


def committed_curves(results: Path, setup: str, names: list[str] | None,
                     steps: int = 1500) -> dict[str, dict]:
    """As curves(), from the committed per-run curves (window 50) and their summaries."""
    by: dict[str, list[tuple[int, np.ndarray]]] = {}
    for curve_file in sorted(results.glob("*_curve.json")):
        result = json.loads((results / f"{curve_file.stem.removesuffix('_curve')}.json").read_text())
        name = label(result)
        trained = result.get("train", {}).get("steps", 1500)
        if (result.get("setup", "mt10") != setup or (names and name not in names)
                or (steps and trained != steps)):
            continue
        by.setdefault(name, []).append(
            (result["seed"], np.array(json.loads(curve_file.read_text())["mse"])))
    out = {}
    for name, runs in by.items():
        runs.sort(key=lambda r: r[0])
        n = min(len(c) for _, c in runs)
        stacked = np.stack([c[:n] for _, c in runs])
        out[name] = {"steps": ((np.arange(n) + 1) * collect_window()).tolist(),
                     "loss": stacked.mean(axis=0).tolist(), "final": stacked[:, -1].tolist(),
                     "final_seeds": [seed for seed, _ in runs]}
    return out


def merge(kept: dict, new: dict, seeds_of: list[int]) -> dict:
    """A committed mean curve of runs whose histories were not kept, joined with the committed
    per-run curves of the label's other seeds (a seed-count-weighted mean). `seeds_of`: every
    seed the label has a summary for; the kept curve's seeds are those without a curve file."""
    if set(new["final_seeds"]) >= set(seeds_of):       # every seed has its own curve now
        return new
    old_seeds = kept.get("final_seeds") or sorted(set(seeds_of) - set(new["final_seeds"]))
    if len(old_seeds) != len(kept["final"]) or set(old_seeds) & set(new["final_seeds"]):
        raise SystemExit(f"cannot join the committed curve (seeds {old_seeds}, "
                         f"{len(kept['final'])} finals) with new seeds {new['final_seeds']}")
    a, b = len(old_seeds), len(new["final_seeds"])
    n = min(len(kept["loss"]), len(new["loss"]))
    loss = (np.asarray(kept["loss"][:n]) * a + np.asarray(new["loss"][:n]) * b) / (a + b)
    finals = dict(zip(old_seeds, kept["final"])) | dict(zip(new["final_seeds"], new["final"]))
    return {"steps": kept["steps"][:n], "loss": loss.tolist(),
            "final": [finals[s] for s in sorted(finals)], "final_seeds": sorted(finals)}


def collect_window() -> int:
    from collect_results import WINDOW
    return WINDOW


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
        if args.window != collect_window():
            raise SystemExit(f"the committed curves have a window of {collect_window()} steps")
        data = committed_curves(HERE / "results", args.setup, names, args.steps)
        kept = Path(args.out).with_suffix(".json")
        if kept.is_file():                  # runs collected before there were curve files
            seeds: dict[str, list[int]] = {}
            for f in sorted((HERE / "results").glob("*.json")):
                r = json.loads(f.read_text())
                if "steps_done" in r:
                    seeds.setdefault(label(r), []).append(r["seed"])
            for name, c in json.loads(kept.read_text()).items():
                if names and name not in names:
                    continue
                data[name] = c if name not in data else merge(c, data[name], seeds.get(name, []))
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
