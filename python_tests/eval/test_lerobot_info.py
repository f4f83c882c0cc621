"""lerobot-eval's eval_info fields from mode's episodes: values by hand, strict JSON (null, never
a bare NaN) where LeRobot would write NaN."""

import json

import pytest

from mode.eval.lerobot_info import lerobot_eval_info, strict_json


def test_fields_by_hand():
    eps = [{"task": "a", "success": True, "sum_reward": 3.0, "max_reward": 2.0, "video": "v0.mp4"},
           {"task": "a", "success": False, "sum_reward": 1.0, "max_reward": 1.0, "video": None},
           {"task": "b", "success": True, "sum_reward": None, "max_reward": None, "video": None}]
    info = lerobot_eval_info(eps, ["a", "b"], "metaworld", eval_s=6.0)
    assert info["per_task"][0] == {"task_group": "metaworld", "task_id": 0, "task": "a", "metrics": {
        "sum_rewards": [3.0, 1.0], "max_rewards": [2.0, 1.0], "successes": [True, False],
        "video_paths": ["v0.mp4"]}}
    assert info["per_task"][1]["metrics"]["sum_rewards"] == [None]
    overall = info["overall"]
    assert overall["pc_success"] == pytest.approx(200 / 3) and overall["n_episodes"] == 3
    assert overall["avg_sum_reward"] == 2.0 and overall["avg_max_reward"] == 1.5
    assert overall["eval_s"] == 6.0 and overall["eval_ep_s"] == 2.0
    assert info["per_group"]["metaworld"]["video_paths"] == ["v0.mp4"]


def test_no_episodes_and_nan_are_null_not_bare_nan():
    info = lerobot_eval_info([], ["a"], "g", eval_s=0.0)
    text = strict_json({**info, "x": float("nan"), "y": [float("inf")]})
    assert "NaN" not in text and "Infinity" not in text
    back = json.loads(text)
    assert back["overall"]["pc_success"] is None and back["x"] is None and back["y"] == [None]
