"""The diagnosis table of docs/RESULTS.md (issue 29) from experiments/diagnose.py's committed
summaries (format mode-diagnosis/1): one row per run, success at each evaluated checkpoint, the
final fit and the routers' sharpness, and the conclusion written for it in notes.toml. A library
of report.py, which renders it as the block diagnosis_<setup>; expert_pairs.py's measurements
(format mode-expert-pairs/1) become the block expert_pairs_<setup>, heldout_error.py's
(mode-heldout-error/1) the block heldout_<setup>.
"""

from __future__ import annotations

import json
import statistics
from fnmatch import fnmatch
from pathlib import Path

FORMAT = "mode-diagnosis/1"
PAIRS = "mode-expert-pairs/1"
HELDOUT = "mode-heldout-error/1"


def setup_of(record: dict) -> str:
    return record.get("setup", "mt10")      # the first runs were written before there were setups


def note_of(stem: str, notes: dict[str, dict]) -> dict:
    """The notes.toml fields of a result file: those of every entry whose stem or glob of stems
    matches it, later entries over earlier."""
    return {k: v for pattern, f in notes.items() if fnmatch(stem, pattern) for k, v in f.items()}


def records_of(results: Path, fmt: str | None, pattern: str = "*.json") -> list[dict]:
    """The committed files matching `pattern`, of format `fmt` (None: any), each with its file
    stem (what notes.toml names)."""
    out = []
    for p in sorted(results.glob(pattern)):
        r = json.loads(p.read_text())
        if isinstance(r, dict) and (fmt is None or r.get("format") == fmt):
            out.append({**r, "_stem": p.stem})
    return out


def diagnosis_records(results: Path) -> list[dict]:
    return records_of(results, FORMAT)


def outcome_mismatches(records: list[dict]) -> list[str]:
    """Runs whose committed per-episode outcomes do not give the success of their curve."""
    bad = []
    for r in records:
        for point in r["curve"]:
            outcomes = r["outcomes"].get(str(point["step"]), [])
            if not outcomes:
                bad.append(f"{r['_stem']} step {point['step']}: no outcomes")
                continue
            by: dict[str, list[bool]] = {}
            for task, _, success in outcomes:
                by.setdefault(task, []).append(bool(success))
            rates = {t: sum(v) / len(v) for t, v in by.items()}
            if any(abs(rates[t] - point["per_task"][t]) > 1e-9 for t in rates) or \
                    set(rates) != set(point["per_task"]):
                bad.append(f"{r['_stem']} step {point['step']}")
    return bad


def diagnosis_table(records: list[dict], notes: dict[str, dict]) -> str:
    """Rows in run order (variant, then steps); columns: the evaluated steps' success (EMA, the
    fixed episode set), the final evaluation on more episodes, raw weights, denoising MSE over
    the last 50 steps, the routers' mean largest probability at the last checkpoint, s/step."""
    steps = sorted({c["step"] for r in records for c in r["curve"]})
    head = ("| run | demos / task | steps | " + " | ".join(f"@{s}" for s in steps) +
            " | final (episodes) | raw weights | denoising MSE | router max prob | s / step |")
    rows = [head, "| --- | ---: | ---: | " + " | ".join("---:" for _ in steps) +
            " | ---: | ---: | ---: | ---: | ---: |"]
    lines = []
    for r in sorted(records, key=lambda r: (r["variant"], r["steps"], r["seed"])):
        at = {c["step"]: c for c in r["curve"]}
        cells = [f"{at[s]['success_mean']:.2f}" if s in at else "" for s in steps]
        final = r.get("final")
        final_cell = (f"{final['success_mean']:.3f} ({final['episodes']})" if final else
                      f"{r['curve'][-1]['success_mean']:.3f} ({r['curve'][-1]['episodes']})")
        raw = f"{r['raw']['success_mean']:.2f}" if r.get("raw") else ""
        router = r["curve"][-1].get("router")
        sharp = f"{statistics.mean(router['max_prob']):.2f}" if router else "(dense)"
        per_step = r.get("train_s_per_step")
        note = note_of(r["_stem"], notes)
        timing = "-" if per_step is None or note.get("timing") == "not comparable" else \
            f"{per_step:.2f}"
        rows.append(f"| {r['variant']} (seed {r['seed']}) | {r['demos_per_task']} | {r['steps']} | "
                    + " | ".join(cells) + f" | {final_cell} | {raw} | {r['final_mse']:.4f} | "
                    f"{sharp} | {timing} |")
        if note.get("conclusion"):
            lines.append(f"- {r['variant']} (seed {r['seed']}, {r['steps']} steps): "
                         f"{note['conclusion']}")
        if note.get("note"):
            lines.append(f"- Note on {r['variant']} (seed {r['seed']}): {note['note']}")
    return "\n".join(rows + ([""] + lines if lines else []))


def pairs_records(results: Path) -> list[dict]:
    return records_of(results, PAIRS, "*_pairs*.json")


def pairs_table(records: list[dict], notes: dict[str, dict]) -> str:
    """One row per measured checkpoint: the denoising error as routed and with every layer
    pinned to its best and worst expert pair (their ratio to routed), the error at the largest
    and smallest sigma, and the simulated success of pinned pairs where measured."""
    rows = ["| run | step | windows | routed error | best pin (ratio) | worst pin (ratio) | "
            "routed / best pin at sigma_max | at sigma_min | pinned success |",
            "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | --- |"]
    lines = []
    for r in records:
        routed, pairs = r["routed"], r["pairs"]
        best, worst = pairs[r["best"]], pairs[r["worst"]]
        ratio = lambda v: v["mean"] / routed["mean"]  # noqa: E731
        first = f"{routed['per_sigma'][0]:.4f} / {best['per_sigma'][0]:.4f}"
        last = f"{routed['per_sigma'][-1]:.2e} / {best['per_sigma'][-1]:.2e}"
        sims = r.get("simulated", {})
        sim = ", ".join(f"{n}: {v['success_mean']:.2f} ({v['episodes_per_task']}/task)"
                        for n, v in sorted(sims.items())) or "-"
        rows.append(f"| {r['run']} | {r['step']} | {r['windows']} | {routed['mean']:.4f} | "
                    f"{r['best']}: {best['mean']:.4f} ({ratio(best):.2f}x) | "
                    f"{r['worst']}: {worst['mean']:.4f} ({ratio(worst):.2f}x) | {first} | "
                    f"{last} | {sim} |")
        note = note_of(r["_stem"], notes)
        if note.get("conclusion"):
            lines.append(f"- {r['run']} at step {r['step']}: {note['conclusion']}")
    return "\n".join(rows + ([""] + lines if lines else []))


def heldout_records(results: Path) -> list[dict]:
    return records_of(results, HELDOUT, "*_heldout.json")


def heldout_table(records: list[dict], runs: list[dict], notes: dict[str, dict]) -> str:
    """One row per measured checkpoint: the success its run's curve has there (runs: the
    diagnosis summaries), and the denoising and sampled-chunk action errors on training windows
    and on held-out demonstrations, with their ratio."""
    # A run's files share its prefix: <prefix>.json (the summary) and <prefix>_heldout.json.
    success = {(r["_stem"], c["step"]): c["success_mean"] for r in runs for c in r["curve"]}
    rows = ["| run | step | success | denoising: train | held-out (ratio) | "
            "action: train | held-out (ratio) |",
            "| --- | ---: | ---: | ---: | ---: | ---: | ---: |"]
    lines = []
    for r in records:
        for step, m in sorted(r["steps"].items(), key=lambda kv: int(kv[0])):
            tr, ho = m["train"], m["held_out"]
            won = success.get((r["_stem"].removesuffix("_heldout"), int(step)))
            rows.append(f"| {r['run']} | {step} | {'-' if won is None else f'{won:.2f}'} | "
                        f"{tr['denoising']:.4f} | {ho['denoising']:.4f} "
                        f"({ho['denoising'] / tr['denoising']:.2f}x) | {tr['action']:.4f} | "
                        f"{ho['action']:.4f} ({ho['action'] / tr['action']:.2f}x) |")
        note = note_of(r["_stem"], notes)
        if note.get("conclusion"):
            lines.append(f"- {r['run']}: {note['conclusion']}")
    return "\n".join(rows + ([""] + lines if lines else []))
