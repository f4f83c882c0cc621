"""NormStats.binary_action_dims: the dimensions a policy's binary_actions would snap."""

import numpy as np

import mode
from policy_fixtures import synthetic_episodes


def dataset_with(tmp_path, edit):
    episodes = synthetic_episodes(n_per_task=2)
    for e in episodes:
        edit(e["actions"])
    path = tmp_path / "demos.hdf5"
    mode.write_demos(path, episodes, attrs={"env": "synthetic"})
    return mode.DemoDataset(str(path), ["state"], chunk=5)


def test_a_gripper_dimension_is_found(tmp_path):
    def edit(a):
        a[:, 1] = np.where(a[:, 1] > 0, 1.0, -1.0)       # open / closed only
        a[:, 2] = 0.25                                     # constant: not two values
    assert mode.NormStats.binary_action_dims(dataset_with(tmp_path, edit)) == [1]


def test_one_value_in_between_disqualifies(tmp_path):
    def edit(a):
        a[:, 0] = np.where(a[:, 0] > 0, 1.0, -1.0)
        a[:, 1] = np.where(a[:, 1] > 0, 1.0, -1.0)
        a[3, 1] = 0.0
    # (every episode gets the in-between value at step 3, so dimension 1 has three values)
    assert mode.NormStats.binary_action_dims(dataset_with(tmp_path, edit)) == [0]


def test_continuous_actions_have_none(tmp_path):
    assert mode.NormStats.binary_action_dims(dataset_with(tmp_path, lambda a: None)) == []
