"""Why a LIBERO policy fails: a saved policy evaluated on the diagnosis episode set with each
episode classed by what it did with the objects (mode.envs.libero_outcome: success, the wrong
object lifted, the goal's object dropped, nothing lifted), per task.

  python experiments/failure_classes.py checkpoints/libero_object_mode_task_table_4000 \
      --name libero_object_mode_task_table_4000 --episodes 10

A policy that confuses the instruction lifts another of the scene's objects; one that grasps
poorly lifts nothing or drops the right one. The two call for different remedies (the goal's
conditioning, against more or better demonstrations). Writes results/failures_<name>.json
directly (the evaluation's journal lives in runs/failures/<name>, so a cut-short run resumes);
report.py renders the block libero_failures.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
from collections import Counter
from pathlib import Path

from common import SETUPS, check_episodes, evaluate_setup, git_commit
from diagnosis_report import note_of, short_names
from mode.envs.libero_outcome import CLASSES

FORMAT = "mode-failure-classes/1"
HERE = Path(__file__).parent


def classify(info: dict) -> dict:
    """Per task and overall: episodes per class (the harness's own counts, eval_info's per-task
    and aggregate "outcomes"), and which objects the wrong-object episodes lifted first; every
    episode as [task, episode, class, first object lifted]."""
    episodes = info["episodes"]
    missing = [(e["task"], e["episode"]) for e in episodes if not e.get("outcome")]
    if missing:
        raise SystemExit(f"{len(missing)} episodes have no outcome class (first: {missing[0]}): "
                         "the setup's tasks must be LIBERO pick-and-place tasks")

    def padded(counts: dict[str, int]) -> dict[str, int]:
        return {c: counts.get(c, 0) for c in CLASSES}

    def closest(mine: list[dict]) -> float | None:
        """The median closest lifted approach to the container of the dropped episodes (None:
        no dropped episode, or an evaluation from before the tracker measured it)."""
        d = [e["outcome"].get("closest_carry_m") for e in mine
             if e["outcome"]["class"] == "dropped"]
        d = [x for x in d if x is not None]
        return float(statistics.median(d)) if d else None
    per_task: dict[str, dict] = {}
    for task, summary in sorted(info["per_task"].items()):
        mine = [e for e in episodes if e["task"] == task]
        per_task[task] = {
            "episodes": summary["episodes"], "goal_object": mine[0]["outcome"]["goal_object"],
            "classes": padded(summary["outcomes"]),
            "wrong_first": dict(Counter(e["outcome"]["first_lifted"] for e in mine
                                        if e["outcome"]["class"] == "wrong_object")),
            "dropped_closest_m": closest(mine)}
    return {"episodes": info["aggregate"]["episodes"],
            "classes": padded(info["aggregate"]["outcomes"]), "per_task": per_task,
            "dropped_closest_m": closest(episodes),
            "outcomes": [[e["task"], e["episode"], e["outcome"]["class"],
                          e["outcome"]["first_lifted"]] for e in episodes]}


def failure_table(records: list[dict], notes: dict[str, dict] | None = None) -> str:
    """One block per evaluated policy: per task, the episodes of each class and the objects
    the wrong-object episodes picked up."""
    notes, out = notes or {}, []
    for r in records:
        m = r["machine"]
        out += [f"`{r['policy']}` ({r['episodes']} episodes, {r['episodes_per_task']} per task; "
                f"{m['cpu']}, {m.get('kernel_isa', '?')} kernels, package "
                f"{m.get('mode_commit', r['git'])[:7]}):", "",
                "| task | success | wrong object | dropped | dropped: closest to target (cm, median) "
                "| not lifted | wrong object lifted first |",
                "| --- | ---: | ---: | ---: | ---: | ---: | --- |"]
        short = short_names(sorted(r["per_task"]))
        rows = [(short[k], v) for k, v in r["per_task"].items()] + \
            [("all", {**r, "wrong_first": {}})]
        for task, t in rows:
            c, n = t["classes"], t["episodes"]
            first = ", ".join(f"{o} {k}" for o, k in sorted(t["wrong_first"].items(),
                                                               key=lambda x: -x[1]))
            near = t.get("dropped_closest_m")
            out.append(f"| {task} | {c['success'] / n:.2f} | {c['wrong_object']} | "
                       f"{c['dropped']} | {'-' if near is None else f'{100 * near:.1f}'} | "
                       f"{c['not_lifted']} | {first or '-'} |")
        conclusion = note_of(r["_stem"], notes).get("conclusion")
        if conclusion:
            out += ["", f"- {conclusion}"]
        out.append("")
    return "\n".join(out).rstrip("\n")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("policy", type=Path, help="a saved policy folder (a checkpoint, a run's policy)")
    p.add_argument("--name", required=True, help="the result's name: results/failures_<name>.json")
    p.add_argument("--setup", default="libero_object",
                   choices=sorted(s for s, v in SETUPS.items() if v.benchmark.startswith("libero")))
    p.add_argument("--episodes", type=int, default=10, help="official initial states per task")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--workers", type=int, default=1)
    p.add_argument("--pytorch", action="store_true", help="evaluate through PyTorch, not "
                   "compile_cached (a policy whose routing cannot be cached)")
    args = p.parse_args(argv)
    if not (args.policy / "config.json").is_file():
        p.error(f"{args.policy} is not a saved policy folder (no config.json)")
    info = evaluate_setup(args.setup, args.policy, "all", args.episodes, args.seed,
                          HERE / "runs" / "failures" / args.name, args.workers,
                          compiled=not args.pytorch)
    check_episodes(info, f"{args.policy}")
    # Named from the repository's root where it lies inside (a committed checkpoint).
    where = args.policy.resolve()
    shown = where.relative_to(HERE.parent) if where.is_relative_to(HERE.parent) else where
    record = {"format": FORMAT, "name": args.name, "policy": str(shown),
              "setup": args.setup, "seed": args.seed, "episodes_per_task": args.episodes,
              "compiled": not args.pytorch, "success_mean": info["aggregate"]["success_mean"],
              **classify(info), "machine": info["machine"], "git": git_commit()}
    from mode.utils.atomic import atomic_write
    target = HERE / "results" / f"failures_{args.name}.json"
    atomic_write(target, lambda q: q.write_text(json.dumps(record, indent=1) + "\n"))
    print(json.dumps({"success_mean": record["success_mean"], **record["classes"]}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
