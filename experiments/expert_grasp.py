"""How each revision of the scripted LIBERO expert grasps: per task and revision, on the first
--episodes official initial states without noise, its success, episode length, the step its
close begins, and how far the object hangs off the gripper's axis while carried.

  python experiments/expert_grasp.py --suite libero_object --episodes 5
  python experiments/report.py --only expert_grasp       # -> the block of RESULTS.md

A close that comes at a step no observation explains (revision 1's tall bottles: the phase
timeout) is what a policy cannot learn to time; an object that hangs off the gripper's axis
(revision 2's bottles, closed while the press still tipped them) is one a policy's carry
drops more easily. The offset is the horizontal distance between the object's origin and the
gripper, median over the steps of the carry phase. Writes results/expert_grasp_<suite>.json.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
from pathlib import Path

import numpy as np

FORMAT = "mode-expert-grasp/1"
HERE = Path(__file__).parent


def episode(env, expert, obj: str, k: int) -> dict:
    """One noise-free episode of `expert` from official state k: what the row is made of."""
    raw, done, close, offsets = env.reset(k), False, None, []
    while not (done or expert.done):
        phase = expert.PHASES[expert.phase]
        if phase == "grasp" and close is None:
            close = env.t
        if phase == "carry":
            gap = np.asarray(raw[f"{obj}_pos"])[:2] - np.asarray(raw["robot0_eef_pos"])[:2]
            offsets.append(1000.0 * float(np.linalg.norm(gap)))
        raw, success, done = env.step(expert.act(raw))
    return {"episode": k, "success": bool(success), "length": env.t, "close_step": close,
            "carry_offset_mm": round(statistics.median(offsets), 2) if offsets else None}


def summary(rows: list[dict]) -> dict:
    """Medians over a task's episodes (success as a rate)."""
    def med(key: str) -> float | None:
        values = [r[key] for r in rows if r[key] is not None]
        return round(float(statistics.median(values)), 2) if values else None
    return {"success": sum(r["success"] for r in rows) / len(rows), "length": med("length"),
            "close_step": med("close_step"), "carry_offset_mm": med("carry_offset_mm")}


def cell(s: dict) -> str:
    """'1.00 / 136 / 49 / 6.0' (success / length / close step / carry offset); '-' for a
    median that has no episodes."""
    def fmt(x: float | None, digits: int = 0) -> str:
        return "-" if x is None else f"{x:.{digits}f}"
    return (f"{s['success']:.2f} / {fmt(s['length'])} / {fmt(s['close_step'])} / "
            f"{fmt(s['carry_offset_mm'], 1)}")


def grasp_table(records: list[dict], notes: dict[str, dict] | None = None) -> str:
    """One row per task, a column group per revision: success, median length, close step and
    carry offset."""
    from diagnosis_report import note_of
    notes, out = notes or {}, []
    for r in records:
        revisions = [str(v) for v in r["revisions"]]
        out += [f"{r['suite']}, official states 0-{r['episodes'] - 1} per task, no noise "
                f"(revisions {', '.join(revisions)}: success / length / close step / carry "
                "offset mm, medians):", "",
                "| task | " + " | ".join(f"revision {v}" for v in revisions) + " |",
                "| --- |" + " --- |" * len(revisions)]
        for task, by_rev in r["tasks"].items():
            name = task.removeprefix("pick_up_the_").split("_and_")[0].replace("_", " ")
            cells = [cell(by_rev[v]["summary"]) for v in revisions]
            out.append(f"| {name} | " + " | ".join(cells) + " |")
        out += ["", f"Run on {r['machine']['cpu']}, package {r['git'][:7]}."]
        conclusion = note_of(r["_stem"], notes).get("conclusion")
        if conclusion:
            out.append(f"- {conclusion}")
    return "\n".join(out)


def main(argv: list[str] | None = None) -> int:
    from common import git_commit
    from mode.envs.libero import LiberoTask, suite_tasks
    from mode.envs.libero_expert import REVISIONS, PickPlaceExpert, goal_of
    from mode.eval.harness import machine_info
    from mode.utils.atomic import atomic_write
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--suite", default="libero_object")
    p.add_argument("--episodes", type=int, default=5, help="official initial states per task")
    p.add_argument("--revisions", default=",".join(map(str, REVISIONS)))
    p.add_argument("--out", type=Path, default=HERE / "results")
    args = p.parse_args(argv)
    revisions = [int(v) for v in args.revisions.split(",")]
    unknown = sorted(set(revisions) - set(REVISIONS))
    if unknown:
        raise SystemExit(f"--revisions {unknown} unknown (the expert has {list(REVISIONS)})")
    if args.episodes < 1:
        raise SystemExit("--episodes must be at least 1")
    tasks = {}
    for index, task in enumerate(suite_tasks(args.suite)):
        env = LiberoTask(args.suite, index, (), 128, "state", None)
        env.expose_raw = True
        goal = goal_of(env.parsed_problem)
        tasks[task] = {}
        for v in revisions:
            # The evaluation's expert seeding (mode.eval.libero): generator seeded by the state.
            rows = [episode(env, PickPlaceExpert(goal, np.random.default_rng(k), v), goal.obj, k)
                    for k in range(args.episodes)]
            tasks[task][str(v)] = {"rows": rows, "summary": summary(rows)}
            print(f"{task} revision {v}: {tasks[task][str(v)]['summary']}", flush=True)
    record = {"format": FORMAT, "suite": args.suite, "episodes": args.episodes,
              "revisions": revisions, "tasks": tasks, "machine": machine_info(),
              "git": git_commit()}
    args.out.mkdir(parents=True, exist_ok=True)
    atomic_write(args.out / f"expert_grasp_{args.suite}.json",
                 lambda p: p.write_text(json.dumps(record, indent=1) + "\n"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
