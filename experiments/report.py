"""Tabulate experiments/runs/*/result.json into the results table of docs/RESULTS.md.

  python experiments/report.py [--runs experiments/runs] [--print]
Rewrites the block between the RESULTS-TABLE markers of docs/RESULTS.md (or prints it) and
copies each run's small result.json into experiments/results/ (committed; checkpoints are not).
"""

from __future__ import annotations

import argparse
import json
import shutil
import statistics
import sys
from pathlib import Path

HERE = Path(__file__).parent
BEGIN, END = "<!-- RESULTS-TABLE -->", "<!-- /RESULTS-TABLE -->"


def load(runs: Path) -> list[dict]:
    return [json.loads(p.read_text()) for p in sorted(runs.glob("*/result.json"))]


def table(results: list[dict]) -> str:
    by: dict[str, list[dict]] = {}
    for r in results:
        by.setdefault(r["run"], []).append(r)
    tasks = sorted({t for r in results for t in r["per_task"]})
    rows = ["| run | seeds | MT10 success | spread | params total / active | GFLOP / forward | "
            "success per GFLOP | train min | replan ms |",
            "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |"]
    for name, rs in by.items():
        s = [r["success_mean"] for r in rs]
        p = rs[0]["parameters"]
        gflop = rs[0]["flops_per_forward"] / 1e9
        lat = [r["replan_ms_median"] for r in rs if r["replan_ms_median"]]
        lat_txt = f"{statistics.mean(lat):.1f}" if lat else "-"
        walls = [r["train_wall_s"] for r in rs if r.get("train_wall_s")]
        train_txt = f"{statistics.mean(walls) / 60:.1f}" if walls else "-"
        rows.append(
            f"| {name} | {len(rs)} | {statistics.mean(s):.3f} | "
            f"{statistics.pstdev(s):.3f} | {p['total'] / 1e6:.2f}M / {p['active'] / 1e6:.2f}M | "
            f"{gflop:.3f} | {statistics.mean(s) / gflop:.1f} | "
            f"{train_txt} | {lat_txt} |")
    rows += ["", "Per task (mean over seeds):", "",
             "| run | " + " | ".join(t.removesuffix("-v3") for t in tasks) + " |",
             "| --- |" + " ---: |" * len(tasks)]
    for name, rs in by.items():
        rows.append(f"| {name} | " + " | ".join(
            f"{statistics.mean(r['per_task'][t] for r in rs):.2f}" for t in tasks) + " |")
    return "\n".join(rows)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--runs", default=str(HERE / "runs"))
    p.add_argument("--doc", default=str(HERE.parent / "docs" / "RESULTS.md"))
    p.add_argument("--print", action="store_true")
    args = p.parse_args(argv)
    results = load(Path(args.runs))
    if not results:
        print(f"no result.json under {args.runs}", file=sys.stderr)
        return 1
    text = table(results)
    if args.print:
        print(text)
        return 0
    keep = HERE / "results"
    keep.mkdir(exist_ok=True)
    for r in Path(args.runs).glob("*/result.json"):
        shutil.copy(r, keep / f"{r.parent.name}.json")
    doc = Path(args.doc)
    body = doc.read_text()
    start, end = body.index(BEGIN) + len(BEGIN), body.index(END)
    doc.write_text(body[:start] + "\n" + text + "\n" + body[end:])
    print(f"updated {doc}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
