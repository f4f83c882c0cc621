"""Issue 29's inference-setting rows: a diagnosis run's policy evaluated again with other values of
its inference settings (given at load time, MoDEPolicy.from_pretrained(dir, **settings); the
saved folder untouched) on the same episode set, episode by episode against the run's
committed outcomes: fewer of each chunk's actions executed before it
replans (n_action_steps; the paper executes all 10), the gripper snapped to open / close
(binary_actions), or both.

  python experiments/inference_eval.py runs/libero_object/diag_mode_4000steps_seed0 \
      --variant n5:n_action_steps=5 --variant grip:binary_actions=[6]
  python experiments/inference_eval.py runs/libero_object/diag_mode_dartpos_15000steps_seed0 \
      --variant switch_age2:replan_on_switch=[6],replan_switch_age=2 --final --workers 2

Paired against the run's last curve evaluation (its --eval-episodes per task), or with --final
against its final one (--final-episodes per task: LIBERO's 50 official states, 500 episodes).

Writes <run>/inference_eval.json, one row per variant, resumable: a variant already in the file
is kept (rows of <run>/horizon.json, this script's first form, come along as n<k>). collect_results.py
copies it as <prefix>_inference_eval.json; report.py renders the block inference_settings.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from common import check_episodes, classes_of, evaluate_setup, git_commit
from diagnosis_report import not_lifted_cell, note_of

FORMAT = "mode-inference-eval/1"


def parse_variant(text: str) -> tuple[str, dict]:
    """'name:key=json[,key=json]' -> (name, {key: value}); values are JSON (5, [6], "x")."""
    name, sep, rest = text.partition(":")
    if not sep or not name or not rest:
        raise ValueError(f"--variant {text!r}: expected name:key=value[,key=value]")
    overrides = {}
    for item in _split(rest):
        key, eq, value = item.partition("=")
        if not eq:
            raise ValueError(f"--variant {text!r}: {item!r} is not key=value")
        overrides[key] = json.loads(value)
    return name, overrides


def _split(text: str) -> list[str]:
    """Split on commas outside brackets ("a=[1,2],b=3" -> ["a=[1,2]", "b=3"])."""
    out, depth, start = [], 0, 0
    for i, ch in enumerate(text):
        if ch in "[{":
            depth += 1
        elif ch in "]}":
            depth -= 1
        elif ch == "," and depth == 0:
            out.append(text[start:i])
            start = i + 1
    return out + [text[start:]]


def legacy(run: Path) -> dict:
    """The rows (and machine) of <run>/horizon.json, this script's first form (n_action_steps
    only); {} without one."""
    old = run / "horizon.json"
    if not old.is_file():
        return {}
    record = json.loads(old.read_text())
    return {"machine": record["machine"], "git": record["git"], "variants": [
        {"name": f"n{h['n_action_steps']}", "overrides": {"n_action_steps": h["n_action_steps"]},
         "git": record["git"], **{k: v for k, v in h.items() if k != "n_action_steps"}}
        for h in record["horizons"]]}


def inference_table(records: list[dict], notes: dict[str, dict] | None = None) -> str:
    """One row per run and variant: success with the run's own settings and with the variant's
    on the same episodes, and in how many episodes the outcome changed each way."""
    notes, lines = notes or {}, []
    rows = ["| run | episodes | settings changed | success (own) | success | difference | lost | "
            "gained | failures: not lifted / dropped / wrong object | CPU |",
            "| --- | ---: | --- | ---: | ---: | ---: | ---: | ---: | --- | --- |"]
    for r in records:
        for v in r["variants"]:
            lost = sum(a and not b for _, _, a, b in v["outcomes"])
            gained = sum(b and not a for _, _, a, b in v["outcomes"])
            changed = ", ".join(f"{k} {json.dumps(x)}" for k, x in v["overrides"].items())
            rows.append(f"| {r['run']} | {v['episodes']} | {changed} | {v['own_success']:.3f} | "
                        f"{v['success']:.3f} | {v['success'] - v['own_success']:+.3f} | {lost} | "
                        f"{gained} | {failures(v.get('outcome_classes'))} | "
                        f"{v.get('machine', r['machine'])['cpu']} |")
        conclusion = note_of(r["_stem"], notes).get("conclusion")
        if conclusion:
            lines.append(f"- {r['run']}: {conclusion}")
    return "\n".join(rows + ([""] + lines if lines else []))


def failures(classes: dict | None) -> str:
    """'38 / 18 / 0' from per-task outcome classes; '-' for a row without them."""
    if not classes:
        return "-"
    total = lambda c: sum(v.get(c, 0) for v in classes.values())  # noqa: E731
    counted = any("never_closed" in v for v in classes.values())
    lifted = not_lifted_cell({"not_lifted": total("not_lifted"),
                              **({"never_closed": total("never_closed")} if counted else {})})
    return f"{lifted} / {total('dropped')} / {total('wrong_object')}"


def outcome_classes(info: dict) -> dict:
    """Per task, how many episodes ended in each of mode.envs.libero_outcome's classes (success,
    wrong object, dropped, not lifted), from an eval_info; {} for a benchmark without them."""
    return {t: classes_of(v) for t, v in info["per_task"].items() if v.get("outcomes")}


def write(target: Path, record: dict) -> None:
    from mode.utils.atomic import atomic_write
    atomic_write(target, lambda p: p.write_text(json.dumps(record, indent=1) + "\n"))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("run", type=Path, help="a diagnose.py run directory with result.json")
    p.add_argument("--variant", action="append", default=[], required=True,
                   help="name:key=value[,key=value] (values in JSON)")
    p.add_argument("--workers", type=int, default=1)
    p.add_argument("--final", action="store_true",
                   help="pair against the run's final evaluation instead of its last curve point")
    args = p.parse_args(argv)
    try:
        variants = [parse_variant(v) for v in args.variant]
    except ValueError as e:
        p.error(str(e))
    run = args.run
    result = json.loads((run / "result.json").read_text())
    step = result["steps"]
    if args.final and not result.get("final"):
        raise SystemExit(f"{run}: result.json has no final evaluation (diagnose.py "
                         "--final-episodes)")
    if args.final:
        episodes, outcomes = result["final"]["episodes_per_task"], result["final"]["outcomes"]
    else:
        episodes, outcomes = result["curve"][-1]["episodes_per_task"], result["outcomes"][str(step)]
    own = {(t, e): ok for t, e, ok in outcomes}
    target = run / "inference_eval.json"
    record = (json.loads(target.read_text()) if target.is_file() else
              {"format": FORMAT, "run": run.name, "setup": result["setup"],
               "seed": result["seed"], "step": step, "variants": [], **legacy(run)})
    done = {(v["name"], v.get("final", False)) for v in record["variants"]}
    if record["variants"] and not target.is_file():         # the first form's rows, kept
        write(target, record)
    for name, overrides in variants:
        folder = run / "inference_eval" / f"eval_{name}{'_final' * args.final}"
        if (name, args.final) in done:
            # A row from before the outcome classes were kept gets them from its evaluation's
            # eval_info.json where that folder is still there.
            row = next(v for v in record["variants"]
                       if (v["name"], v.get("final", False)) == (name, args.final))
            if "outcome_classes" not in row and (folder / "eval_info.json").is_file():
                row["outcome_classes"] = outcome_classes(
                    json.loads((folder / "eval_info.json").read_text()))
                write(target, record)
            continue
        t0 = time.perf_counter()
        info = evaluate_setup(result["setup"], run / "policy", "all", episodes, result["seed"],
                              folder, args.workers, result["compiled_eval"], settings=overrides)
        check_episodes(info, f"{run} {name}")
        got = {(e["task"], e["episode"]): bool(e["success"]) for e in info["episodes"]}
        if set(got) != set(own):
            raise SystemExit(f"{run}: the {name} evaluation's episodes differ from the run's")
        record["variants"].append({
            "name": name, "overrides": overrides, "episodes": len(got), "final": args.final,
            "own_success": sum(own.values()) / len(own), "success": sum(got.values()) / len(got),
            "per_task": {t: v["success_mean"] for t, v in info["per_task"].items()},
            "eval_wall_s": time.perf_counter() - t0, "git": git_commit(), "machine": info["machine"],
            "outcome_classes": outcome_classes(info),
            "outcomes": [[t, e, own[(t, e)], got[(t, e)]] for t, e in sorted(got)]})
        record.update(machine=info["machine"], git=git_commit())
        write(target, record)
        v = record["variants"][-1]
        print(f"{run.name}: own {v['own_success']:.3f}, {name} {v['success']:.3f}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
