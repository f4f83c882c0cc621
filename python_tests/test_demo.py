"""`mode demo` end to end on a tiny budget: it collects, trains, evaluates through compile_cached
and writes a summary whose figures are its own output."""

import json

import pytest

pytest.importorskip("metaworld")

from mode.demo import run_demo  # noqa: E402


def test_demo_runs_end_to_end_and_writes_its_summary(tmp_path, capsys):
    summary = run_demo(tmp_path, tasks="reach-v3,button-press-topdown-v3", demos_per_task=4,
                       train_minutes=0.05, eval_episodes=1, workers=1)
    written = json.loads((tmp_path / "demo_summary.json").read_text())
    assert written == json.loads(json.dumps(summary))
    assert written["collect"]["episodes"] == 8
    assert written["train_steps"] >= 20
    assert set(written["per_task"]) == {"reach-v3", "button-press-topdown-v3"}
    assert 0.0 <= written["success_mean"] <= 1.0
    lat = written["latency"]
    assert lat["speedup"] == pytest.approx(lat["pytorch_ms"] / lat["compile_cached_ms"])
    eval_info = json.loads((tmp_path / "eval" / "eval_info.json").read_text())
    assert eval_info["compiled"] and eval_info["aggregate"]["episodes"] == 2
    assert "predict_action_chunk, batch 1" in capsys.readouterr().out
