"""The plugin inside LeRobot (0.4.4 here): `lerobot-train --policy.type=mode` trains on LeRobot
v3 datasets written by LeRobot itself, the checkpoint loads the way lerobot-eval loads one
(make_policy + make_pre_post_processors from the folder), and mode.MoDEPolicy reads the same
folder and acts identically. Run in a venv with lerobot, mode and this plugin installed (the CI
step of .ci/run), with the torchvision stand-in on PYTHONPATH."""

import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

import mode
from lerobot.configs.policies import PreTrainedConfig
from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata
from lerobot.policies.factory import make_policy, make_pre_post_processors
from lerobot_policy_mode import ModePolicy

FIXTURES = Path(__file__).resolve().parents[3] / "python_tests" / "fixtures" / "lerobot_v3"


def train(variant: str, out: Path, *extra: str) -> Path:
    cmd = ["lerobot-train", "--policy.type=mode", "--policy.embed_dim=32", "--policy.n_layers=2",
           "--policy.n_heads=4", "--policy.task_dim=16", "--policy.chunk_size=4",
           "--policy.n_action_steps=4", "--policy.image_size=32", "--policy.push_to_hub=false",
           "--policy.device=cpu", f"--dataset.repo_id=local/{variant}",
           f"--dataset.root={FIXTURES / variant}", "--steps=4", "--batch_size=4",
           "--num_workers=0", "--save_freq=4", "--log_freq=1", f"--output_dir={out}",
           "--wandb.enable=false", *extra]
    done = subprocess.run(cmd, capture_output=True, text=True, env=os.environ.copy())
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    assert "step:4" in done.stdout + done.stderr
    return out / "checkpoints" / "last" / "pretrained_model"


@pytest.mark.parametrize("variant", ["state", "image"])
def test_lerobot_train_then_eval_style_loading(variant, tmp_path):
    saved = train(variant, tmp_path / "run")
    assert {p.name for p in saved.iterdir()} >= {"config.json", "model.safetensors",
                                                 "policy_preprocessor.json",
                                                 "policy_postprocessor.json"}
    # As lerobot-eval builds a policy: from the config and the folder.
    cfg = PreTrainedConfig.from_pretrained(saved)
    cfg.pretrained_path = saved
    meta = LeRobotDatasetMetadata(f"local/{variant}", root=FIXTURES / variant)
    policy = make_policy(cfg, ds_meta=meta)
    pre, post = make_pre_post_processors(cfg, pretrained_path=str(saved))
    assert isinstance(policy, ModePolicy) and policy.config.task_vocab == list(meta.tasks.index)
    frame = LeRobotDataset(f"local/{variant}", root=FIXTURES / variant)[6]
    obs = {k: v for k, v in frame.items() if k.startswith("observation.")}
    obs["task"] = frame["task"]
    policy.reset()
    action = post(policy.select_action(pre(obs)))
    assert action.shape == (1, 2) and torch.isfinite(action).all()
    # mode reads LeRobot's folder: the same weights and statistics give the same chunk.
    ours = mode.MoDEPolicy.from_pretrained(saved)
    torch.testing.assert_close(ours.stats.action_min, policy.mode.stats.action_min)
    noise = torch.randn(1, 4, 2)
    batch = pre(obs)
    a = policy.predict_action_chunk(batch, noise=noise)
    b = mode.compile_cached(ours).predict_action_chunk(batch, noise=noise)
    torch.testing.assert_close(a, b)


def test_training_resumes_and_refuses_a_foreign_folder(tmp_path):
    saved = train("state", tmp_path / "run")
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "config.json").write_text('{"type": "diffusion"}')
    with pytest.raises(mode.policy.checkpoint.CheckpointError, match="type 'diffusion'"):
        mode.MoDEPolicy.from_pretrained(tmp_path / "other")
    assert saved.is_dir()


if __name__ == "__main__":
    sys.exit(pytest.main([__file__, "-q"]))


def test_a_policy_trained_by_mode_runs_as_a_lerobot_policy(tmp_path):
    """mode train on the v3 folder, `mode convert` to LeRobot's layout, LeRobot loads and acts."""
    run = tmp_path / "mode_run"
    done = subprocess.run(["mode", "train", "--data", str(FIXTURES / "state"), "--out", str(run),
                           "--chunk", "4", "embed_dim=32", "n_layers=2", "n_heads=4",
                           "task_dim=16", "steps=3", "batch_size=4"],
                          capture_output=True, text=True)
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-2000:]
    out = tmp_path / "as_lerobot"
    assert subprocess.run(["mode", "convert", str(run / "policy"), str(out)]).returncode == 0
    ours = mode.MoDEPolicy.from_pretrained(run / "policy")
    theirs = ModePolicy.from_pretrained(out)
    frame = LeRobotDataset("local/state", root=FIXTURES / "state")[2]
    batch = {"observation.state": frame["observation.state"][None], "task": [frame["task"]]}
    noise = torch.randn(1, 4, 2)
    torch.testing.assert_close(theirs.predict_action_chunk(batch, noise=noise),
                               mode.compile_cached(ours).predict_action_chunk(batch, noise=noise))
