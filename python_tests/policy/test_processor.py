"""mode.policy.processor: LeRobot batches (action_is_pad, observation.image, task_index, images of
any size) train and act exactly as the same batch in mode's keys."""

import numpy as np
import pytest
import torch

import mode
from mode.data import collate
from mode.policy.processor import fit_image, lerobot_inputs, tasks_of
from policy_fixtures import make_file, tiny_policy


def test_fit_image_crops_the_centre_square_then_resizes():
    img = torch.arange(4 * 6, dtype=torch.uint8).reshape(1, 1, 4, 6).expand(2, 3, 4, 6)
    out = fit_image(img, 4)                          # a square crop of the right size: no resize
    assert out.dtype == torch.uint8 and out.shape == (2, 3, 4, 4)
    assert torch.equal(out, img[..., :, 1:5])
    const = torch.full((3, 10, 7), 0.25)             # unbatched, float: resized, still constant
    resized = fit_image(const, 5)
    assert resized.shape == (3, 5, 5) and torch.allclose(resized, torch.full((3, 5, 5), 0.25))
    same = torch.rand(3, 8, 8)
    assert fit_image(same, 8) is same
    # The resize is PIL's antialiased bilinear one (the usual reference), to rounding.
    from PIL import Image
    frame = np.random.default_rng(0).integers(0, 255, (20, 24, 3), dtype=np.uint8)
    ours = fit_image(torch.from_numpy(frame).permute(2, 0, 1), 16).permute(1, 2, 0).numpy()
    ref = np.asarray(Image.fromarray(frame[:, 2:22]).resize((16, 16), Image.BILINEAR))
    assert np.abs(ours.astype(int) - ref.astype(int)).max() <= 1


class Cfg:
    cameras = ["wrist"]
    image_size = 8
    goal = "task"
    task_names = ["open the drawer", "push the block"]


def test_lerobot_keys_map_onto_mode_keys():
    pad = torch.tensor([[False, False, True], [False, True, True]])
    batch = {"action_is_pad": pad, "observation.image": torch.zeros(2, 3, 8, 8),
             "task_index": torch.tensor([1, 0])}
    out = lerobot_inputs(batch, Cfg)
    assert out["action_mask"].tolist() == [[1, 1, 0], [1, 0, 0]]
    assert "observation.images.wrist" in out and "observation.image" not in out
    assert out["task"] == ["push the block", "open the drawer"] and "task_index" not in out
    assert tasks_of(1, Cfg.task_names) == "push the block"
    # Given task strings win over task_index (LeRobot's batches carry both).
    assert lerobot_inputs({"task_index": torch.tensor([0]), "task": ["x"]}, Cfg)["task"] == ["x"]


@pytest.mark.parametrize("batch, message", [
    ({"action_is_pad": torch.tensor([[0, 1]])}, "expected booleans"),
    ({"action_is_pad": torch.tensor([[False, True]]), "action_mask": torch.tensor([[1.0, 1.0]])},
     "disagree"),
    ({"task_index": torch.tensor([2])}, r"task_index \[2\]: outside the policy's 2 tasks"),
    ({"task_index": torch.tensor([0.5])}, "expected an int"),
    ({"observation.image": torch.zeros(1, 3, 8, 8),
      "observation.images.wrist": torch.zeros(1, 3, 8, 8)}, "give one"),
])
def test_bad_lerobot_inputs_are_named(batch, message):
    with pytest.raises(ValueError, match=message):
        lerobot_inputs(batch, Cfg)


def test_observation_image_needs_exactly_one_camera():
    class Two(Cfg):
        cameras = ["a", "b"]
    with pytest.raises(ValueError, match=r"cameras \['a', 'b'\]"):
        lerobot_inputs({"observation.image": torch.zeros(1, 3, 8, 8)}, Two)


def test_a_policy_without_task_names_refuses_task_index():
    class NoNames(Cfg):
        task_names = []
    with pytest.raises(ValueError, match="no task_names"):
        lerobot_inputs({"task_index": torch.tensor([0])}, NoNames)


@pytest.fixture(scope="module")
def camera_data(tmp_path_factory):
    path = tmp_path_factory.mktemp("cam") / "d.hdf5"
    return mode.DemoDataset(make_file(path, n_per_task=1, length=(8, 10), image_size=16),
                            ["state", "corner_image"], chunk=5)


def test_a_lerobot_batch_trains_like_the_mode_batch(camera_data):
    policy = tiny_policy(camera_data, cameras=["corner"], image_size=16, resnet_depth=18,
                         shift_pad=0)
    names = sorted(set(camera_data.instructions.values()))
    policy.config.task_names = names
    items = [camera_data[i] for i in (0, 3, 7, 12)]
    ours = collate(items, policy.config)
    theirs = {k: v for k, v in ours.items() if k not in ("action_mask", "task")}
    theirs["action_is_pad"] = ours["action_mask"] == 0
    theirs["task_index"] = torch.tensor([names.index(t) for t in ours["task"]])
    theirs["observation.image"] = theirs.pop("observation.images.corner")
    torch.manual_seed(0)
    a, _ = policy(ours, generator=torch.Generator().manual_seed(1))
    b, _ = policy(theirs, generator=torch.Generator().manual_seed(1))
    assert torch.equal(a, b)


def test_larger_frames_act_as_their_fitted_copies(camera_data):
    policy = tiny_policy(camera_data, cameras=["corner"], image_size=16).eval()
    big = torch.randint(0, 255, (3, 20, 24), dtype=torch.uint8)
    state = np.zeros(6, np.float32)
    noise = torch.randn(1, 5, 3)
    task = sorted(set(camera_data.instructions.values()))[0]
    a = policy.predict_action_chunk({"observation.state": state, "observation.images.corner": big,
                                     "task": task}, noise=noise)
    b = policy.predict_action_chunk({"observation.state": state, "task": task,
                                     "observation.images.corner": fit_image(big, 16)}, noise=noise)
    assert a.shape == (5, 3) and torch.equal(a, b)
