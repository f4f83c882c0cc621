"""`mode demo` end to end on a tiny budget: it collects, trains, evaluates through compile_cached
and writes a summary whose figures are its own output."""

import json

import pytest

pytest.importorskip("metaworld")

from mode.demo import run_demo  # noqa: E402


def test_demo_runs_end_to_end_and_writes_its_summary(tmp_path, capsys):
    summary = run_demo(tmp_path, tasks="reach-v3,button-press-topdown-v3", demos_per_task=4,
                       train_steps=12, eval_episodes=2, workers=1)
    written = json.loads((tmp_path / "demo_summary.json").read_text())
    assert written == json.loads(json.dumps(summary))
    assert written["collect"]["episodes"] == 8
    # A fixed number of steps, whatever the CPU's speed, and the run trained exactly that many.
    assert written["train_steps"] == written["train_steps_done"] == 12
    history = json.loads((tmp_path / "run" / "history.json").read_text())
    assert [h["step"] for h in history] == list(range(1, 13))
    assert written["expected_train_minutes"] > 0
    # The summary's success is the evaluation's own, task by task and episode by episode.
    eval_info = json.loads((tmp_path / "eval" / "eval_info.json").read_text())
    assert eval_info["compiled"] and eval_info["aggregate"]["episodes"] == 4
    assert written["per_task"] == {t: v["success_mean"] for t, v in eval_info["per_task"].items()}
    assert set(written["per_task"]) == {"reach-v3", "button-press-topdown-v3"}
    outcomes = [float(e["success"]) for e in eval_info["episodes"]]
    assert written["success_mean"] == pytest.approx(sum(outcomes) / len(outcomes))
    assert written["episodes"] == len(outcomes) == 4
    lat = written["latency"]
    assert lat["speedup"] == pytest.approx(lat["pytorch_ms"] / lat["compile_cached_ms"])
    out = capsys.readouterr().out
    assert "predict_action_chunk, batch 1" in out and "for 12 steps" in out and "expect about" in out
