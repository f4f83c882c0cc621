"""A mode policy in LeRobot's pretrained-model layout (for the lerobot_policy_mode plugin): the
folder has LeRobot's files and fields, and mode reads it back to the same policy."""

import json

import pytest
import torch

import mode
from mode.cli import main
from mode.policy.checkpoint import CheckpointError
from policy_fixtures import make_file, tiny_policy


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    path = make_file(tmp_path_factory.mktemp("data") / "demos.hdf5", n_per_task=2)
    return mode.DemoDataset(path, ["state"], chunk=5)


def test_mode_reads_back_its_lerobot_layout(dataset, tmp_path):
    policy = tiny_policy(dataset, state_norm="min_max").eval()
    policy.save_pretrained(tmp_path / "ours")
    assert main(["convert", str(tmp_path / "ours"), str(tmp_path / "lerobot")]) == 0
    folder = tmp_path / "lerobot"
    assert {p.name for p in folder.iterdir()} == {"config.json", "model.safetensors",
                                                 "policy_preprocessor.json",
                                                 "policy_postprocessor.json"}
    cfg = json.loads((folder / "config.json").read_text())
    assert cfg["type"] == "mode" and cfg["chunk_size"] == 5 and cfg["state_norm"] == "min_max"
    assert cfg["input_features"] == {"observation.state": {"type": "STATE", "shape": [6]}}
    assert cfg["output_features"] == {"action": {"type": "ACTION", "shape": [3]}}
    again = mode.MoDEPolicy.from_pretrained(folder)
    assert again.config == policy.config
    obs = {"observation.state": torch.randn(2, 6), "task": list(policy.config.task_vocab[:2])}
    noise = torch.randn(2, 5, 3)
    torch.testing.assert_close(again.predict_action_chunk(obs, noise=noise),
                               policy.predict_action_chunk(obs, noise=noise))


def test_refusals(dataset, tmp_path):
    from mode.policy.lerobot_layout import save_lerobot_layout
    goal_state = mode.DemoDataset(dataset.path, ["state"], chunk=5, goal_key="state")
    with pytest.raises(ValueError, match="only instruction-conditioned"):
        save_lerobot_layout(tiny_policy(goal_state, goal="state"), tmp_path / "x")
    (tmp_path / "diffusion").mkdir()
    (tmp_path / "diffusion" / "config.json").write_text('{"type": "diffusion"}')
    with pytest.raises(CheckpointError, match="type 'diffusion', not one saved by "
                                              "lerobot_policy_mode"):
        mode.MoDEPolicy.from_pretrained(tmp_path / "diffusion")
