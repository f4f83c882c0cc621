"""Rebuild the tables of docs/RESULTS.md (and the README's demo paragraph) from committed files
only: experiments/results/*.json (run summaries, collected from experiments/runs/** by
collect_results.py), their training curves and per-episode outcomes, and the hand-written
annotations of experiments/notes.toml.

  python experiments/report.py [--print] [--only KEY]   # rewrite (or print) the blocks
  python experiments/report.py --check                  # exit 1 naming any block that differs
Rewrites the block between each pair of markers `<!-- RESULTS:<key> -->` and
`<!-- /RESULTS:<key> -->`, where <key> is a setup of experiments/compare.py (mt10, mt50,
images), mt10_ablations, <setup>_long (experiments/long_eval.py), "cached"
(experiments/cached_eval.py), "image_cost" (experiments/image_cost.py) or one of
COMMITTED_BLOCKS. The denoising loss of a run whose history was not kept (the runs before
collect_results.py) comes from experiments/results/legacy_curves.json (each seed's final
50-step mean, as experiments/curves.py computed it from the histories).
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tomllib
from pathlib import Path

from collect_results import read_episodes
from diagnosis_report import (FORMAT as DIAGNOSIS, diagnosis_records, diagnosis_table,
                              heldout_records, heldout_table, note_of, outcome_mismatches,
                              paired_seeds, pairs_records, pairs_table, records_of,
                              seed_pairs_table, setup_of, short_names)
from failure_classes import FORMAT as FAILURES, failure_table
from expert_grasp import FORMAT as EXPERT_GRASP, grasp_table as expert_grasp_table
from grasp_trace import FORMAT as GRASP_TRACE, grasp_table
from inference_eval import FORMAT as INFERENCE_EVAL, inference_table
from mode.utils import doc_blocks
from precision_eval import FORMAT as PRECISION_AUTO, precision_table
from rtc_report import rtc_plot, rtc_table
from common import label

HERE = Path(__file__).parent
RESULTS = HERE / "results"
RTC_FILES = "*_rtc_eval.json"          # async_eval.py delay's files, as collected
DOCS = HERE.parent / "docs"
CHECKPOINTS = HERE.parent / "checkpoints"     # the committed policies (publish_checkpoint.py)


def notes(path: Path = HERE / "notes.toml") -> dict[str, dict]:
    """Annotations by result stem or glob of stems: `note` (text printed under its table) and
    `timing` ("not comparable": its training time is left out of the tables) and, for the
    diagnosis runs, `conclusion` (the sentence its row of the diagnosis table ends with)."""
    table = tomllib.loads(path.read_text()) if path.is_file() else {}
    for stem, fields in table.items():
        unknown = set(fields) - {"note", "timing", "conclusion"}
        if unknown:
            raise SystemExit(f"{path}: [{stem}] has unknown keys {sorted(unknown)}")
    return table


def summaries(results: Path) -> list[dict]:
    """The run summaries (result.json copies) among the committed files, annotated."""
    ann = notes()
    out = []
    for r in records_of(results, None, "*.json"):
        if "steps_done" in r and r.get("format") != DIAGNOSIS:
            fields = note_of(r["_stem"], ann)
            out.append({**r, **{f"_{k}": v for k, v in fields.items()}})
    return out


def final_mse(record: dict, results: Path, legacy: dict[str, dict]) -> float | None:
    """The EDM denoising loss (no load-balancing term) over a run's last 50 steps."""
    curve = results / f"{record['_stem']}_curve.json"
    if curve.is_file():
        return json.loads(curve.read_text())["mse"][-1]
    return legacy.get((label(record), record["seed"]))


def legacy_finals(setup: str) -> dict[tuple[str, int], float]:
    """(label, seed) -> final loss of the runs collected before there were per-run curve files
    (experiments/results/legacy_curves.json, see curves.py)."""
    path = RESULTS / "legacy_curves.json"
    legacy = json.loads(path.read_text()).get(setup, {}) if path.is_file() else {}
    return {(name, seed): v for name, c in legacy.items()
            for seed, v in zip(c["final_seeds"], c["final"])}


def notes_text(records: list[dict]) -> str:
    """The annotations of a table's runs, as lines under it."""
    seeds: dict[tuple[str, str], list[int]] = {}
    for r in records:
        if r.get("_note"):
            seeds.setdefault((label(r), r["_note"]), []).append(r["seed"])
    lines = [f"- {name} seed{'s' if len(s) > 1 else ''} {', '.join(map(str, sorted(s)))}: {note}"
             for (name, note), s in seeds.items()]
    return "\n\nNotes (experiments/notes.toml):\n\n" + "\n".join(lines) if lines else ""


def grouped(records: list[dict]) -> dict[str, list[dict]]:
    """Records by label: the comparisons' runs first, then those trained for other lengths."""
    by: dict[str, list[dict]] = {}
    for r in records:
        by.setdefault(label(r), []).append(r)
    return {n: by[n] for n in sorted(by, key=lambda n: n != by[n][0]["run"])}


def table(results: list[dict]) -> str:
    by = grouped(results)
    tasks = sorted({t for r in results for t in r["per_task"]})
    short = short_names(tasks)
    rows = ["| run | seeds | success | spread | params total / active | GFLOP / forward | "
            "success per GFLOP | train min | replan ms |",
            "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |"]
    for name, rs in by.items():
        s = [r["success_mean"] for r in rs]
        p = rs[0]["parameters"]
        gflop = rs[0]["flops_per_forward"] / 1e9
        lat = [r["replan_ms_median"] for r in rs if r["replan_ms_median"]]
        lat_txt = f"{statistics.mean(lat):.1f}" if lat else "-"
        # Minutes for all steps at the rate of the steps timed (a resumed run times only the
        # steps after its checkpoint; the first runs recorded the wall time of the whole fit).
        walls = [r["train_s_per_step"] * r["steps_done"] if r.get("train_s_per_step")
                 else r.get("train_wall_s") for r in rs if r.get("_timing") != "not comparable"]
        walls = [w for w in walls if w]
        train_txt = f"{statistics.mean(walls) / 60:.1f}" if walls else "-"
        rows.append(
            f"| {name} | {len(rs)} | {statistics.mean(s):.3f} | "
            f"{statistics.pstdev(s):.3f} | {p['total'] / 1e6:.2f}M / {p['active'] / 1e6:.2f}M | "
            f"{gflop:.3f} | {statistics.mean(s) / gflop:.1f} | "
            f"{train_txt} | {lat_txt} |")
    rows += ["", "Per task (mean over seeds):", ""]

    def rate(name: str, task: str) -> str:
        return f"{statistics.mean(r['per_task'][task] for r in by[name]):.2f}"
    if len(tasks) <= 10:
        rows += ["| run | " + " | ".join(short[t] for t in tasks) + " |",
                 "| --- |" + " ---: |" * len(tasks)]
        rows += [f"| {n} | " + " | ".join(rate(n, t) for t in tasks) + " |" for n in by]
    else:                                   # MT50: one row per task
        rows += ["| task | " + " | ".join(by) + " |", "| --- |" + " ---: |" * len(by)]
        rows += [f"| {short[t]} | " + " | ".join(rate(n, t) for n in by) + " |"
                 for t in tasks]
    return "\n".join(rows) + notes_text(results)


# The ablations of the paper, as variants of the default MoDE run (experiments/compare.py RUNS).
ABLATIONS = {
    "mode": "noise routing, 4 experts, top-2, gamma_LB 0.01, noise token + noise in attention",
    "top1": "top-1 of 4 experts",
    "shared_expert": "one always-on expert + top-1 of the other 3",
    "lb_0.1": "gamma_LB 0.1",
    "lb_0.001": "gamma_LB 0.001",
    "film": "FiLM noise conditioning per block (no noise token)",
    "no_noise_token": "noise embedding in attention only",
    "no_noise_attention": "noise token only",
}


def ablation_table(results: list[dict]) -> str:
    """Each variant beside the default on the same seeds: a paired difference, since a seed
    fixes the data order, the initialisation draw and the evaluation layouts alike."""
    by = {name: {r["seed"]: r for r in results if label(r) == name} for name in ABLATIONS}
    base = by["mode"]
    rows = ["| variant | what changes | seeds | success per seed | mean | minus `mode` on the "
            "same seeds | denoising loss, last 50 steps | active params | replan ms |",
            "| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |"]
    for name, what in ABLATIONS.items():
        rs = by[name]
        if not rs:
            continue
        seeds = sorted(rs)
        s = [rs[k]["success_mean"] for k in seeds]
        paired = [rs[k]["success_mean"] - base[k]["success_mean"] for k in seeds if k in base]
        diff = "-" if name == "mode" or not paired else f"{statistics.mean(paired):+.3f}"
        mse = [rs[k]["final_mse"] for k in seeds if rs[k]["final_mse"] is not None]
        rows.append(
            f"| `{name}` | {what} | {','.join(map(str, seeds))} | "
            f"{' / '.join(f'{v:.3f}' for v in s)} | {statistics.mean(s):.3f} | {diff} | "
            f"{f'{statistics.mean(mse):.3f}' if mse else '-'} | "
            f"{rs[seeds[0]]['parameters']['active'] / 1e6:.2f}M | "
            f"{statistics.mean(rs[k]['replan_ms_median'] for k in seeds):.1f} |")
    return "\n".join(rows)


def length_table(records: list[dict]) -> str:
    """The main pair at 1500 and 3000 steps, seed by seed (runs <name> and <name>_3000steps)."""
    by = {(label(r), r["seed"]): r for r in records}
    rows = ["| run | seed | success at 1500 steps | at 3000 steps | denoising loss, last 50 steps: "
            "1500 / 3000 | tasks below 1.0 at 3000 steps | train min (3000) |",
            "| --- | ---: | ---: | ---: | ---: | --- | ---: |"]
    seeds = sorted({s for (n, s) in by if n.endswith("_3000steps")})
    for seed in seeds:
        for name in ("mode", "dense_active"):
            long, short = by.get((f"{name}_3000steps", seed)), by.get((name, seed))
            if long is None:
                continue
            below = sorted(((v, t) for t, v in long["per_task"].items() if v < 1.0))
            tasks = ", ".join(f"{t.removesuffix('-v3')} {v:.2f}" for v, t in below) or "-"
            losses = " / ".join("-" if r is None or r.get("final_mse") is None else
                                f"{r['final_mse']:.3f}" for r in (short, long))
            timed = long.get("_timing") != "not comparable" and long.get("train_s_per_step")
            minutes = f"{long['train_s_per_step'] * long['steps_done'] / 60:.1f}" if timed else "-"
            before = "-" if short is None else f"{short['success_mean']:.3f}"
            rows.append(f"| `{name}` | {seed} | {before} | {long['success_mean']:.3f} | "
                        f"{losses} | {tasks} | {minutes} |")
    return "\n".join(rows)


def long_table(records: list[dict]) -> str:
    """long_eval.py summaries: success over more layouts per task, beside the same checkpoints'
    20-layout success; the standard error is the binomial one of all episodes pooled."""
    by = grouped(records)
    rows = ["| run | seeds | layouts per task | episodes | success | spread | standard error | "
            "same checkpoints, 20 per task |", "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |"]
    for name, rs in by.items():
        s = [r["success_mean"] for r in rs]
        n = sum(r["episodes"] for r in rs)
        mean = sum(r["success_mean"] * r["episodes"] for r in rs) / n
        rows.append(f"| {name} | {len(rs)} | {rs[0]['episodes_per_task']} | {n} | {mean:.3f} | "
                    f"{statistics.pstdev(s):.3f} | {(mean * (1 - mean) / n) ** 0.5:.3f} | "
                    f"{statistics.mean(r['success_mean_20'] for r in rs):.3f} |")
    tasks = sorted({t for r in records for t in r["per_task"]})
    rows += ["", "Per task (mean over seeds):", "",
             "| run | " + " | ".join(t.removesuffix("-v3") for t in tasks) + " |",
             "| --- |" + " ---: |" * len(tasks)]
    rows += [f"| {n} | " + " | ".join(f"{statistics.mean(r['per_task'][t] for r in rs):.2f}"
                                      for t in tasks) + " |" for n, rs in by.items()]
    return "\n".join(rows)


def cached_table(records: list[dict]) -> str:
    """Every inference path of a checkpoint; the action-error columns exist for evaluations
    made since the int8 / bf16 compute paths (2026-12-16)."""
    rows = ["| run | path | success | vs fp32 | agrees with PyTorch | action err vs fp32 (mean / "
            "max) | replan ms median | p95 |",
            "| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: |"]
    for r in records:
        for path, v in r["paths"].items():
            diff = v.get("success_minus_fp32")
            err = v.get("action_err_vs_fp32")
            err_txt = "" if err is None else f"{err['mean_abs']:.1e} / {err['max_abs']:.1e}"
            rows.append(f"| {r['run']} seed {r['seed']} ({setup_of(r)}) | {path} | "
                        f"{v['success_mean']:.3f} | {'' if diff is None else f'{diff:+.3f}'} | "
                        f"{v['agree_with_pytorch']:.3f} | "
                        f"{err_txt} | "
                        f"{v['replan_ms_median']:.1f} | {v['replan_ms_p95']:.1f} |")
    return "\n".join(rows)


def async_table(records: list[dict]) -> str:
    """MT10 success of each AsyncPolicy joining mode (experiments/async_eval.py success)."""
    names = list(records[0]["variants"])
    seeds = [r["seed"] for r in records]
    rows = ["| runner | settings | " + " | ".join(f"seed {s}" for s in seeds) +
            " | mean | vs sync |", "| --- | --- |" + " ---: |" * (len(seeds) + 2)]
    sync = statistics.mean(r["variants"]["sync"]["success_mean"] for r in records)
    for name in names:
        rates = [r["variants"][name]["success_mean"] for r in records]
        settings = records[0]["variants"][name]["settings"]
        text = "synchronous, horizon = chunk" if settings is None else ", ".join(
            f"{k}={v}" for k, v in settings.items())
        mean = statistics.mean(rates)
        rows.append(f"| {name} | {text} | " + " | ".join(f"{x:.3f}" for x in rates) +
                    f" | {mean:.3f} | {mean - sync:+.3f} |")
    episodes = records[0]["variants"]["sync"]["episodes"]
    rows.append(f"\n{episodes} episodes per seed and runner (the same layouts and noise); "
                f"commit {records[0]['git'][:7]}.")
    return "\n".join(rows)


def sampling_table(results: Path) -> str:
    """Per-sample against per-token expert draws in training (router_sampling), beside dense,
    at 1500 steps on the same seeds and data order (experiments/compare.py)."""
    # The loss column is the denoising MSE for every run (MoDE's training loss adds
    # gamma_LB x LB, which the dense twin has not: MSE is compared with MSE).
    rows = ["| run | training draws | seed 0 | seed 1 | seed 2 | mean | std | denoising MSE "
            "(last 50 steps) | train min (each seed) |",
            "| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |"]
    legacy = legacy_finals("mt10")
    what = {"mode": "one expert pair per sample", "token_sampling": "one pair per token",
            "dense_active": "(dense: no experts)"}
    for run, text in what.items():
        recs = [{**json.loads(f.read_text()), "_stem": f.stem}
                for f in sorted(results.glob(f"{run}_seed[0-9].json"))]
        if not recs:
            continue
        mses = [final_mse(r, results, legacy) for r in recs]
        mse = (f"{statistics.mean(mses):.4f}" if all(m is not None for m in mses) else "-")
        rates = [r["success_mean"] for r in recs]
        minutes = ", ".join("-" if not r.get("train_wall_s") else f"{r['train_wall_s'] / 60:.1f}"
                            for r in recs)
        std = statistics.pstdev(rates) if len(rates) > 1 else 0.0
        rows.append(f"| {run} | {text} | " + " | ".join(f"{x:.3f}" for x in rates) + " |" +
                    " |" * (3 - len(rates)) + f" {statistics.mean(rates):.3f} | {std:.3f} | "
                    f"{mse} | {minutes} |")
    retrained = [json.loads(f.read_text()) for f in
                 sorted(results.glob("mode_seed[0-9]_cached_eval_isa.json"))]
    if retrained:
        rates = [r["paths"]["cached_fp32"]["success_mean"] for r in retrained]
        rows.append("| mode, retrained on the Xeon | one expert pair per sample | " +
                    " | ".join(f"{x:.3f}" for x in rates) +
                    f" | {statistics.mean(rates):.3f} | {statistics.pstdev(rates):.3f} | | |")
    return "\n".join(rows)


def latency_table(result: dict) -> str:
    """Control-step latency, synchronous vs AsyncPolicy (experiments/async_eval.py latency)."""
    rows = ["| policy | chunk ms (alone) | control Hz | runner | step ms p50 | p99 | p99 after "
            "step 0 | max after step 0 | mean | success | episodes |",
            "| --- | ---: | ---: | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |"]
    for r in result["rows"]:
        runner = r["runner"] if r["async"] is None else \
            f"async (lead {r['async']['lead']}, {r['async']['on_late']})"
        rows.append(f"| {r['policy']} | {r['chunk_ms_alone']:.1f} | {r['control_hz']:g} | "
                    f"{runner} | {r['step_ms_p50']:.2f} | {r['step_ms_p99']:.1f} | "
                    f"{r['step_ms_p99_steady']:.1f} | {r['step_ms_max_steady']:.1f} | "
                    f"{r['step_ms_mean']:.2f} | {r['success_mean']:.2f} | {r['episodes']} |")
    cpu = result["cpu"]
    rows.append(f"\nCPU: {cpu.get('model')}, {cpu.get('cores')} cores; compile_cached "
                f"compute={result['compute']}; tasks {', '.join(result['tasks'])}; commit "
                f"{result['git'][:7]}.")
    return "\n".join(rows)


def cost_table(cost: dict) -> str:
    rows = ["| run | batch | s / step | samples / s | 1500 steps (h) | replan ms PyTorch | "
            "replan ms compile_cached |", "| --- | ---: | ---: | ---: | ---: | ---: | ---: |"]
    for name, r in cost["runs"].items():
        cached = r.get("replan_ms_cached_fp32")
        rows.append(f"| {name} | {r['batch']} | {r['step_s']:.2f} | {r['samples_per_s']:.1f} | "
                    f"{r['projected_train_h']:.1f} | {r['replan_ms_pytorch']:.0f} | "
                    f"{'-' if cached is None else f'{cached:.0f}'} |")
    rows.append(f"\nCollection with both cameras rendering: "
                f"{cost['collect_s_per_demo']:.1f} s per demonstration (2 workers).")
    return "\n".join(rows)


def seed_table(records: list[dict], runs: tuple[str, str] = ("mode", "dense_active")) -> str:
    """Two runs seed by seed (same seed: same data order, initial weights of the same generator
    and the same evaluation episodes), with the paired difference."""
    by = {(r["run"], r["seed"]): r["success_mean"] for r in records if label(r) in runs}
    seeds = sorted({s for (_, s) in by if all((n, s) in by for n in runs)})
    a, b = runs
    rows = [f"| seed | {a} | {b} | {a} - {b} |", "| ---: | ---: | ---: | ---: |"]
    rows += [f"| {s} | {by[a, s]:.3f} | {by[b, s]:.3f} | {by[a, s] - by[b, s]:+.3f} |"
             for s in seeds]
    if seeds:
        diff = [by[a, s] - by[b, s] for s in seeds]
        rows.append(f"| mean | {statistics.mean(by[a, s] for s in seeds):.3f} | "
                    f"{statistics.mean(by[b, s] for s in seeds):.3f} | "
                    f"{statistics.mean(diff):+.3f} |")
    return "\n".join(rows)


def blocks(results: Path = RESULTS) -> dict[str, str]:
    """Every block of RESULTS.md made from the run summaries and the evaluations beside them."""
    records = summaries(results)
    setups = sorted({setup_of(r) for r in records})
    for setup in setups:
        rs = [r for r in records if setup_of(r) == setup]
        legacy = legacy_finals(setup)
        for r in rs:
            r["final_mse"] = final_mse(r, results, legacy)
    out = {setup: table([r for r in records if setup_of(r) == setup]) for setup in setups}
    libero = [r for r in records if setup_of(r) == "libero_object"]
    if libero:
        out["libero_object_seeds"] = seed_table(libero)
    mt10 = [r for r in records if setup_of(r) == "mt10"]
    if any(r["run"] in ABLATIONS and r["run"] != "mode" for r in mt10):
        out["mt10_ablations"] = ablation_table(mt10)
    if any(label(r).endswith("_3000steps") for r in mt10):
        out["mt10_length"] = length_table(mt10)
    longer = records_of(results, None, "*_long_eval_*.json")
    for setup in sorted({setup_of(r) for r in longer}):
        out[f"{setup}_long"] = long_table([r for r in longer if setup_of(r) == setup])
    cached = records_of(results, None, "*_cached_eval.json")
    if cached:
        out["cached"] = cached_table(cached)
    cost = results / "image_cost.json"
    if cost.is_file():
        out["image_cost"] = cost_table(json.loads(cost.read_text()))
    diag = diagnosis_records(results)
    for setup in sorted({r["setup"] for r in diag}):
        out[f"diagnosis_{setup}"] = diagnosis_table([r for r in diag if r["setup"] == setup],
                                                    notes())
        if paired_seeds([r for r in diag if r["setup"] == setup]):
            out[f"diagnosis_{setup}_seeds"] = seed_pairs_table(
                [r for r in diag if r["setup"] == setup])
    pinned = pairs_records(results)
    for setup in sorted({r["setup"] for r in pinned}):
        out[f"expert_pairs_{setup}"] = pairs_table([r for r in pinned if r["setup"] == setup],
                                                   notes())
    heldout = heldout_records(results)
    for setup in sorted({r["setup"] for r in heldout}):
        out[f"heldout_{setup}"] = heldout_table([r for r in heldout if r["setup"] == setup],
                                                diag, notes())
    rtc = records_of(results, None, RTC_FILES)
    if rtc:
        out["rtc_delay"] = rtc_table(rtc, notes())
    cards = [json.loads(c.read_text()) for c in sorted(CHECKPOINTS.glob("*/card.json"))]
    if cards:
        out["checkpoints"] = checkpoints_table(cards)
    changed = records_of(results, INFERENCE_EVAL, "*_inference_eval.json")
    if changed:
        out["inference_settings"] = inference_table(changed, notes())
    checked = records_of(results, PRECISION_AUTO, "*_precision_auto.json")
    if checked:
        out["precision_auto"] = precision_table(checked, notes())
    classed = records_of(results, FAILURES, "failures_*.json")
    if classed:
        out["libero_failures"] = failure_table(classed, notes())
    traced = records_of(results, GRASP_TRACE, "grasp_trace_*.json")
    if traced:
        out["grasp_trace"] = grasp_table(traced, notes())
    revised = records_of(results, EXPERT_GRASP, "expert_grasp_*.json")
    if revised:
        out["expert_grasp"] = expert_grasp_table(revised, notes())
    return out


def checkpoints_table(cards: list[dict], results: Path = RESULTS) -> str:
    """The committed checkpoints (checkpoints/*/card.json): what each scored, how to evaluate
    it, and what its command gave when run from the checkout
    (results/checkpoint_<name>_eval.json: mode eval's eval_info, outcomes per episode)."""
    rows = ["| checkpoint | setup | variant | demos / task | steps | success (episodes) | "
            "parameters (active) | evaluate | the command gave |",
            "| --- | --- | --- | ---: | ---: | ---: | ---: | --- | --- |"]
    for c in cards:
        run = results / f"checkpoint_{c['name']}_eval.json"
        if run.is_file():
            r = json.loads(run.read_text())
            s = json.loads((HERE.parent / c["summary"]).read_text())
            final = s.get("final") or {"outcomes": s["outcomes"][str(c["steps"])]}
            level = (s.get("final") or s).get("machine", s["machine"])["kernel_isa"]
            own = {(t, k): ok for t, k, ok in final["outcomes"]}
            differ = sum(bool(e["success"]) != own[(e["task"], e["episode"])]
                         for e in r["episodes"])
            gave = (f"{r['aggregate']['success_mean']:.3f} ({r['aggregate']['episodes']}; "
                    f"{r['machine']['cpu']}, {r['machine']['kernel_isa']} kernels, package "
                    f"{r['machine']['mode_commit'][:7]}; {differ} episodes differ from the "
                    f"run's, evaluated with {level} kernels)")
        else:
            gave = "not run yet"
        rows.append(f"| `checkpoints/{c['name']}` | {c['setup']} | {c['variant']} (seed "
                    f"{c['seed']}) | {c['demos_per_task']} | {c['steps']} | "
                    f"{c['success_mean']:.3f} ({c['episodes']}) | "
                    f"{c['parameters']['active'] / 1e6:.2f} M | `{c['eval_command']}` | "
                    f"{gave} |")
    return "\n".join(rows)


def episode_mismatches(results: Path = RESULTS) -> list[str]:
    """Runs whose committed episodes do not give their summary's success per task."""
    bad = []
    for r in summaries(results):
        path = results / f"{r['_stem']}_episodes.jsonl.gz"
        if not path.is_file():
            continue
        by: dict[str, list[bool]] = {}
        for e in read_episodes(path):
            by.setdefault(e["task"], []).append(bool(e["success"]))
        rates = {t: sum(v) / len(v) for t, v in by.items()}
        if (set(rates) != set(r["per_task"]) or
                any(abs(rates[t] - r["per_task"][t]) > 1e-9 for t in rates)):
            bad.append(r["_stem"])
    return bad


def expert_table(records: list[dict]) -> str:
    """LIBERO's scripted experts on each suite's official initial states (`mode eval --policy
    expert --benchmark <suite>`; eval_info.json without its episode list)."""
    rows = ["| suite | expert revision | task | success | episodes | mean length |",
            "| --- | ---: | --- | ---: | ---: | ---: |"]
    for r in records:
        revision = r.get("expert_revision", 1)       # recorded since revision 2
        for task, t in r["per_task"].items():
            rows.append(f"| {r['benchmark']} | {revision} | {task.replace('_', ' ')} | "
                        f"{t['success_mean']:.2f} | {t['episodes']} | {t['mean_length']:.0f} |")
        a = r["aggregate"]
        rows.append(f"| {r['benchmark']} | {revision} | **all tasks** | "
                    f"**{a['success_mean']:.3f}** | {a['episodes']} | |")
    cpu = records[0]["machine"] if records else {}
    rows.append(f"\nEach episode starts from one of the task's 50 official initial states; "
                f"episodes end at success or at the suite's step limit. torch "
                f"{cpu.get('torch', '?')}, {cpu.get('cores', '?')} cores.")
    return "\n".join(rows)


def usage_table(runs: dict[str, str]) -> str:
    """Router sharpness per load-balancing weight (seed 0), from experiments/expert_usage.py's
    committed maps (docs/expert_usage_mt10_<run>_seed0.json) and the runs' success."""
    rows = ["| gamma_LB | MT10 success | mean / largest router probability over sigma, per "
            "layer | distinct pairs in the 10-step schedule, per layer |",
            "| --- | ---: | --- | --- |"]
    for run, gamma in runs.items():
        usage = json.loads((DOCS / f"expert_usage_mt10_{run}_seed0.json").read_text())
        top = [[max(p) for p in layer] for layer in usage["probs"]]       # [L][S]
        pairs = [len({tuple(sorted(e)) for e in layer}) for layer in usage["schedule_experts"]]
        success = json.loads((RESULTS / f"{run}_seed0.json").read_text())["success_mean"]
        rows.append(f"| {gamma} | {success:.3f} | "
                    + " ".join(f"{statistics.mean(t):.2f}" for t in top) + " / "
                    + " ".join(f"{max(t):.2f}" for t in top) + " | "
                    + " ".join(map(str, pairs)) + " |")
    return "\n".join(rows)


# Blocks of the other experiment scripts' outputs, committed by the scripts themselves.
OTHER_BLOCKS = {
    # Every inference path (fp32; bf16 and int8 weights; bf16 and int8 W8A8 compute) of a
    # checkpoint retrained on the AVX-512/AMX Xeon (experiments/cached_eval.py of 2026-12-16).
    "cached_isa": lambda: cached_table(records_of(RESULTS, None, "*_cached_eval_isa.json")),
    # AsyncPolicy's joining modes on the same checkpoints (experiments/async_eval.py success),
    # and the control-loop latency with and without it (async_eval.py latency).
    "async": lambda: async_table(records_of(RESULTS, None, "mode_seed*_async_eval.json")),
    # Training-time expert draws per sample vs per token (experiments/compare.py --runs
    # token_sampling, collected into results/token_sampling_seed<k>.json).
    "router_sampling": lambda: sampling_table(RESULTS),
    "async_latency": lambda: latency_table(json.loads((RESULTS / "async_latency.json").read_text())),
    "lb_usage": lambda: usage_table({"lb_0.1": "0.1 (`lb_0.1`)",
                                     "mode": "0.01 (`mode`, the paper's default)",
                                     "lb_0.001": "0.001 (`lb_0.001`)"}),
    # The scripted LIBERO experts (mode eval --policy expert --benchmark libero_object ...).
    "libero_expert": lambda: expert_table(records_of(RESULTS, None, "libero_*_expert_r*_eval.json")),
}


def results_blocks() -> dict[str, str]:
    """Every block of RESULTS.md, from committed files."""
    return {**blocks(), **{key: make() for key, make in OTHER_BLOCKS.items()}}


def demo_text(summaries: list[dict]) -> str:
    """The README's paragraph on `mode demo` and one row per committed run (docs/demo/*.json,
    each a run's own demo_summary.json): the runs since the demo trains a fixed number of steps
    first, the older time-budget runs after them."""
    fixed = [d for d in summaries if "train_steps_done" in d]
    d = (fixed or summaries)[-1]
    tasks = d["per_task"]
    demos = d["collect"]["episodes"] // max(len(tasks), 1) if isinstance(
        d["collect"].get("episodes"), int) else "?"
    text = (f"`mode demo` collects {demos} scripted-expert demonstrations for each of "
            f"Meta-World's MT10 tasks, trains a small MoDE ({d['parameters']['total'] / 1e6:.1f}M "
            f"parameters, {d['parameters']['active'] / 1e6:.1f}M active) for a fixed "
            f"{d['train_steps']} steps on the CPU (it prints the time to expect first), "
            f"evaluates the EMA policy through `compile_cached` on {d['episodes_per_task']} "
            f"held-out layouts per task and prints the per-task success table and the "
            f"`compile_cached` speed-up. Runs measured (`docs/demo/`, each run's own summary; "
            f"success over MT10, {d['episodes']} episodes, one seed; chunk latency at batch 1):\n\n"
            "| CPU | commit | training | train min | total min | MT10 success | PyTorch ms | "
            "compiled ms (precision; fp32 before 'auto') |\n|---|---|---|---:|---:|---:|---:|---:|\n")
    order = fixed + [s for s in summaries if s not in fixed]
    for s in order:
        lat = s["latency"]
        how = (f"{s['train_steps']} steps" if s in fixed else
               f"{s['train_steps']} steps (a time budget, before fixed steps)")
        text += (f"| {s['cpu']['model']} ({s['cpu']['cores']} cores, {s['cpu']['kernel_isa']}) "
                 f"| {(s['commit'] or '?')[:7]} | {how} | {s['train_minutes']:.1f} | "
                 f"{s['timings']['total_s'] / 60:.1f} | {s['success_mean']:.2f} | "
                 f"{lat['pytorch_ms']:.1f} | {lat['compile_cached_ms']:.1f}"
                 f"{' (' + lat['compile_cached_precision'] + ')' if 'compile_cached_precision' in lat else ''} |\n")
    per_task = ", ".join(f"{t.removesuffix('-v3')} {r:.2f}" for t, r in sorted(tasks.items()))
    return text + f"\nPer task in the first row: {per_task}."


def demo_summaries() -> list[dict]:
    """docs/demo/*.json in name order."""
    return [json.loads(p.read_text()) for p in sorted((HERE.parent / "docs" / "demo").glob("*.json"))]


README_BLOCKS = {
    # The README's `mode demo` paragraph: `mode demo --out mode-demo && cp
    # mode-demo/demo_summary.json docs/demo/<cpu>_<commit>.json` then `report.py --only demo`.
    "demo": lambda: demo_text(demo_summaries()),
}


def replace_blocks(body: str, texts: dict[str, str], doc: Path) -> str:
    return doc_blocks.replace_blocks(body, texts, "RESULTS", str(doc))


def check(results_doc: Path, readme: Path) -> int:
    """Regenerate every block from committed files; 1 (naming them) if a doc differs from
    them or a run's committed episodes contradict its summary."""
    stale = []
    for doc, texts in ((results_doc, results_blocks()),
                       (readme, {k: make() for k, make in README_BLOCKS.items()})):
        body = doc.read_text()
        stale += [f"{doc.name}:{key}" for key, text in texts.items()
                  if replace_blocks(body, {key: text}, doc) != body]
        missing = [key for key in doc_blocks.marked_keys(body, "RESULTS") if key not in texts]
        stale += [f"{doc.name}:{key} (no committed files make it)" for key in missing]
    bad = episode_mismatches() + outcome_mismatches(diagnosis_records(RESULTS))
    if stale or bad:
        if stale:
            print(f"stale blocks (regenerate with report.py): {stale}", file=sys.stderr)
        if bad:
            print(f"episodes contradict their summaries: {bad}", file=sys.stderr)
        return 1
    print(f"every block of {results_doc.name} and {readme.name} matches its committed files")
    return 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--doc", default=str(DOCS / "RESULTS.md"))
    p.add_argument("--print", action="store_true")
    p.add_argument("--only", help="regenerate only this block")
    p.add_argument("--check", action="store_true",
                   help="fail if a block made from committed files differs from the docs")
    args = p.parse_args(argv)
    readme = HERE.parent / "README.md"
    doc = Path(args.doc)
    if args.check:
        return check(doc, readme)
    if args.only in README_BLOCKS:
        readme.write_text(replace_blocks(readme.read_text(),
                                         {args.only: README_BLOCKS[args.only]()}, readme))
        print(f"updated {readme}: {args.only}")
        return 0
    texts = results_blocks()
    if args.only:
        if args.only not in texts:
            raise SystemExit(f"unknown block {args.only!r}; known: {sorted(texts)} "
                             f"and {sorted(README_BLOCKS)}")
        texts = {args.only: texts[args.only]}
    if args.print:
        for key, text in texts.items():
            print(f"## {key}\n\n{text}\n")
        return 0
    doc.write_text(replace_blocks(doc.read_text(), texts, doc))
    if "rtc_delay" in texts:             # the figure beside its table
        rtc_plot(records_of(RESULTS, None, RTC_FILES), DOCS / "rtc_delay.png")
    print(f"updated {doc}: {', '.join(texts)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
