"""An evaluation cut short resumes from its journal: only the missing episodes run, and the result
equals an uninterrupted evaluation's; a journal of another evaluation is never mixed in."""

from __future__ import annotations

import json

import pytest

from mode.eval import run_evaluation
from mode.eval.journal import JOURNAL

TASKS = ["a", "b"]
JOBS = [{"task": t, "seed": 0, "episode": k, "layout_seed": 100 * i + k}
        for i, t in enumerate(TASKS) for k in range(5)]
META = {"benchmark": "toy", "policy": None, "agent": "scored"}


def evaluate(out, marks, meta=META, policy=None):
    args = {"marks": str(marks)} | ({"policy": str(policy)} if policy else {})
    return run_evaluation("faulty_episodes:make_scored", args,
                          [dict(j) for j in JOBS], TASKS, [0], out, workers=0, timeout_s=60.0,
                          progress=False, meta=meta)


def ran(marks) -> set[str]:
    return {p.name for p in marks.glob("ran-*")}


def interrupted(tmp_path, out=None, policy=None):
    """An evaluation stopped at task a's episode 3: its journal holds episodes 0-2 of task a."""
    out, marks = out or tmp_path / "out", tmp_path / "marks"
    marks.mkdir()
    (marks / "interrupt").touch()
    with pytest.raises(KeyboardInterrupt):
        evaluate(out, marks, policy=policy)
    for p in marks.glob("ran-*"):
        p.unlink()
    return out, marks


def strip(info):
    return [{k: v for k, v in e.items() if k != "wall_s"} for e in info["episodes"]]


def test_resume_runs_only_the_missing_episodes_and_matches_an_uninterrupted_run(tmp_path):
    out, marks = interrupted(tmp_path)
    lines = (out / JOURNAL).read_text().splitlines()
    assert json.loads(lines[0])["format"] == "mode-eval-journal/1"
    assert [json.loads(x)["episode"] for x in lines[1:]] == [0, 1, 2]

    info = evaluate(out, marks)
    assert ran(marks) == {"ran-a-3", "ran-a-4"} | {f"ran-b-{k}" for k in range(5)}
    assert info["aggregate"]["resumed_episodes"] == 3
    assert not (out / JOURNAL).exists()                # eval_info.json holds every episode now
    on_disk = json.loads((out / "eval_info.json").read_text())
    assert on_disk["aggregate"]["episodes"] == 10

    whole_marks = tmp_path / "whole_marks"
    whole_marks.mkdir()
    whole = evaluate(tmp_path / "whole", whole_marks)
    assert whole["aggregate"]["resumed_episodes"] == 0
    assert strip(info) == strip(whole)
    assert info["per_task"] == whole["per_task"]
    # layout seeds 0, 3 (task a) and 102, 105 ... : success where the seed is a multiple of 3
    assert info["per_task"]["a"]["success_mean"] == pytest.approx(2 / 5)


def test_a_journal_of_another_evaluation_is_kept_aside_not_mixed_in(tmp_path):
    out, marks = interrupted(tmp_path)
    info = evaluate(out, marks, meta={**META, "compiled": True})
    assert len(ran(marks)) == 10                       # every episode ran again
    assert info["aggregate"]["resumed_episodes"] == 0
    stale = list(out.glob(f"{JOURNAL}.stale-*"))
    assert len(stale) == 1 and len(stale[0].read_text().splitlines()) == 4


def test_a_line_torn_by_a_kill_is_skipped_and_the_next_record_starts_a_new_line(tmp_path):
    out, marks = interrupted(tmp_path)
    with open(out / JOURNAL, "a") as f:
        f.write('{"task": "a", "seed": 0, "epis')      # the write a kill cut off
    (marks / "interrupt").write_text("b")
    with pytest.raises(KeyboardInterrupt):             # a-3, a-4, b-0..2 journaled, then stopped
        evaluate(out, marks)
    assert ran(marks) == {"ran-a-3", "ran-a-4", "ran-b-0", "ran-b-1", "ran-b-2"}
    info = evaluate(out, marks)
    assert info["aggregate"]["resumed_episodes"] == 8
    assert [(e["task"], e["episode"]) for e in info["episodes"]] == \
        [(t, k) for t in TASKS for k in range(5)]


def test_a_journal_inside_its_policy_folder_resumes_and_new_weights_start_over(tmp_path):
    """mode eval's default output is <policy>/eval: the journal growing there is not part of the
    policy's fingerprint, while changed weights are."""
    policy = tmp_path / "policy"
    policy.mkdir()
    (policy / "model.safetensors").write_bytes(b"weights v1")
    out, marks = interrupted(tmp_path, out=policy / "eval", policy=policy)
    info = evaluate(out, marks, policy=policy)
    assert info["aggregate"]["resumed_episodes"] == 3

    (marks / "interrupt").touch()
    with pytest.raises(KeyboardInterrupt):
        evaluate(out, marks, policy=policy)
    (policy / "model.safetensors").write_bytes(b"weights v2")        # retrained in place
    info = evaluate(out, marks, policy=policy)
    assert info["aggregate"]["resumed_episodes"] == 0
    assert list(out.glob(f"{JOURNAL}.stale-*"))
