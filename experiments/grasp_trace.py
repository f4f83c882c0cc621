"""Where a LIBERO policy closes its gripper: for one pick-and-place task, the scripted expert and a
saved policy each run the first --episodes official initial states, and the step at which each
first commands the gripper closed is recorded with the gripper's offset from the goal object's
origin (x, y and height, mm), the yaw left to turn and the commanded move.

  python experiments/grasp_trace.py experiments/runs/libero_object/diag_mode_dartpos_4000steps_seed0 \
      --task cream_cheese --episodes 10

A policy that fails its grasps by closing too high, or beside the object, needs other data
than one that closes in place and loses the object on the lift. The policy runs through
compile_cached fp32 with the evaluation's noise seeding (torch.manual_seed(episode)), the expert
with the evaluation's expert seeding. Writes results/grasp_trace_<setup>_<run>_<task>.json;
report.py renders the block grasp_trace.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
from pathlib import Path

import numpy as np
import torch

from common import git_commit
from mode.envs.libero import LiberoTask, suite_tasks
from mode.envs.libero_expert import PickPlaceExpert, goal_of, wrap, yaw
from mode.eval.harness import load_agent, machine_info
from mode.utils.atomic import atomic_write

FORMAT = "mode-grasp-trace/1"
HERE = Path(__file__).parent


def close_point(raw: dict, action: np.ndarray, obj: str, t: int) -> dict:
    """The gripper against the object at the step it first commands a close."""
    eef = np.asarray(raw["robot0_eef_pos"], dtype=np.float64)
    d = (eef - np.asarray(raw[f"{obj}_pos"], dtype=np.float64)) * 1000.0
    turn = wrap(yaw(raw[f"{obj}_quat"]) - yaw(raw["robot0_eef_quat"]), np.pi)
    return {"t": t, "dx_mm": round(float(d[0]), 1), "dy_mm": round(float(d[1]), 1),
            "dxy_mm": round(float(np.hypot(d[0], d[1])), 1), "dz_mm": round(float(d[2]), 1),
            "yaw_left": round(float(turn), 3),
            "move_mm": [round(float(v), 1) for v in action[:3] * 50.0]}   # 5 cm per unit


def trace(env: LiberoTask, act, episode: int, obj: str) -> dict:
    """One episode from official state `episode`; act(raw, obs) -> action."""
    torch.manual_seed(episode)                   # the evaluation harness's noise seeding
    raw, done, closed = env.reset(episode), False, None
    while not done:
        action = np.asarray(act(raw, env.policy_obs(raw)), dtype=np.float64).reshape(-1)
        if closed is None and action[6] > 0:
            closed = close_point(raw, action, obj, env.t)
        raw, success, done = env.step(action)
    outcome = env.episode_outcome() or {}
    return {"episode": episode, "success": bool(success), "class": outcome.get("class"),
            "close": closed}


def summary(rows: list[dict]) -> dict:
    """Median close height and offset, over successful and failed episodes apart."""
    out = {}
    for name, ok in (("success", True), ("failed", False)):
        pts = [r["close"] for r in rows if r["success"] == ok and r["close"]]
        out[name] = {"episodes": len(pts),
                     "median_dz_mm": round(statistics.median(p["dz_mm"] for p in pts), 2)
                     if pts else None,
                     "median_dxy_mm": round(statistics.median(p["dxy_mm"] for p in pts), 2)
                     if pts else None}
    return out


def grasp_table(records: list[dict], notes: dict[str, dict] | None = None) -> str:
    """One row per traced policy and the expert beside it: where each closes the gripper, in
    its successful and failed episodes (medians)."""
    from diagnosis_report import note_of
    notes, out = notes or {}, []
    out += ["| run | task | episodes | who | successes | close height (mm, success / failed) "
            "| close offset xy (mm, success / failed) |",
            "| --- | --- | ---: | --- | ---: | --- | --- |"]

    def fmt(v: float | None) -> str:
        return "-" if v is None else f"{v:.1f}"
    for r in records:
        task = r["task"].removeprefix("pick_up_the_").split("_and_")[0].replace("_", " ")
        for who in ("expert", "policy"):
            s = r[who]["summary"]
            out.append(f"| {r['run']} | {task} | {r['episodes']} | {who} | "
                       f"{s['success']['episodes']} | {fmt(s['success']['median_dz_mm'])} / "
                       f"{fmt(s['failed']['median_dz_mm'])} | "
                       f"{fmt(s['success']['median_dxy_mm'])} / "
                       f"{fmt(s['failed']['median_dxy_mm'])} |")
    machines = sorted({f"{r['machine']['cpu']} ({r['machine'].get('kernel_isa', '?')} kernels), "
                       f"package {r['machine'].get('mode_commit', r['git'])[:7]}"
                       for r in records})
    out += ["", f"Traced on {'; '.join(machines)}."]
    for r in records:
        conclusion = note_of(r["_stem"], notes).get("conclusion")
        if conclusion:
            out.append(f"- {r['run']}: {conclusion}")
    return "\n".join(out)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("run", type=Path, help="a diagnosis run (its policy/ folder is traced)")
    p.add_argument("--task", required=True, help="a word of the task's name, e.g. cream_cheese")
    p.add_argument("--suite", default="libero_object")
    p.add_argument("--episodes", type=int, default=10)
    p.add_argument("--out", type=Path, default=HERE / "results")
    args = p.parse_args(argv)
    names = suite_tasks(args.suite)
    matches = [i for i, t in enumerate(names) if args.task in t]
    if len(matches) != 1:
        raise SystemExit(f"--task {args.task!r} matches {len(matches)} of {args.suite}'s tasks")
    index = matches[0]
    agent = load_agent(str(args.run / "policy"), True, "float32")
    env = LiberoTask(args.suite, index, (), 128, agent.config.state_key, None)
    goal = goal_of(env.parsed_problem)
    expert_rows, policy_rows = [], []
    for k in range(args.episodes):
        expert = PickPlaceExpert(goal, np.random.default_rng(k))   # mode.eval.libero's seeding
        env.expose_raw = True
        expert_rows.append(trace(env, lambda raw, obs: expert.act(raw), k, goal.obj))
        env.expose_raw = False
        agent.reset()
        policy_rows.append(trace(env, lambda raw, obs: agent.select_action(obs), k, goal.obj))
        print(f"episode {k}: expert {expert_rows[-1]['close']}, policy {policy_rows[-1]['close']}"
              f" ({policy_rows[-1]['class']})", flush=True)
    record = {"format": FORMAT, "run": args.run.name, "setup": args.suite, "task": names[index],
              "goal_object": goal.obj, "episodes": args.episodes,
              "expert": {"rows": expert_rows, "summary": summary(expert_rows)},
              "policy": {"rows": policy_rows, "summary": summary(policy_rows)},
              "machine": machine_info(), "git": git_commit()}
    args.out.mkdir(parents=True, exist_ok=True)
    atomic_write(args.out / f"grasp_trace_{args.suite}_{args.run.name}_{args.task}.json",
                 lambda p: p.write_text(json.dumps(record, indent=1) + "\n"))
    print(json.dumps({"expert": record["expert"]["summary"],
                      "policy": record["policy"]["summary"]}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
