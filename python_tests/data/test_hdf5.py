import h5py
import numpy as np
import pytest
import torch

import mode
from mode.data import DatasetError
from policy_fixtures import make_file, synthetic_episodes


def test_windows_padding_and_masks(tmp_path):
    eps = [{"actions": np.arange(6, dtype=np.float32).reshape(3, 2),
            "obs": {"state": np.arange(3, dtype=np.float32).reshape(3, 1)}, "instruction": "a"},
           {"actions": np.ones((12, 2), np.float32), "obs": {"state": np.zeros((12, 1), np.float32)},
            "instruction": "b"}]
    mode.write_demos(tmp_path / "d.hdf5", eps)
    ds = mode.DemoDataset(tmp_path / "d.hdf5", ["state"], chunk=5, goal_key="state")
    assert len(ds) == 15
    first = ds[0]
    assert first["actions"].tolist() == [[0, 1], [2, 3], [4, 5], [4, 5], [4, 5]]
    assert first["action_mask"].tolist() == [1, 1, 1, 0, 0]
    last = ds[2]
    assert last["actions"][0].tolist() == [4, 5] and last["action_mask"].tolist() == [1, 0, 0, 0, 0]
    assert last["obs"]["state"].tolist() == [2.0] and last["goal_state"].tolist() == [2.0]
    assert first["instruction"] == "a" and ds[3]["instruction"] == "b"
    assert ds[3]["action_mask"].sum() == 5


def test_libero_instruction_and_layout_are_read(tmp_path):
    path = tmp_path / "libero.hdf5"
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        data.attrs["problem_info"] = '{"language_instruction": "put the bowl on the plate"}'
        g = data.create_group("demo_0")
        g.create_dataset("actions", data=np.zeros((4, 7), np.float32))
        g.create_dataset("obs/joint_states", data=np.zeros((4, 7), np.float32))
    ds = mode.DemoDataset(path, ["joint_states"], chunk=10)
    assert ds[0]["instruction"] == "put the bowl on the plate" and len(ds) == 4


def test_bad_files_give_clear_errors(tmp_path):
    with pytest.raises(DatasetError, match="no such file"):
        mode.DemoDataset(tmp_path / "missing.hdf5", ["state"])
    (tmp_path / "junk.hdf5").write_bytes(b"not hdf5 at all")
    with pytest.raises(DatasetError, match="not a readable HDF5"):
        mode.DemoDataset(tmp_path / "junk.hdf5", ["state"])
    with h5py.File(tmp_path / "empty.hdf5", "w") as f:
        f.create_group("data")
    with pytest.raises(DatasetError, match="no demonstrations"):
        mode.DemoDataset(tmp_path / "empty.hdf5", ["state"])
    path = make_file(tmp_path / "d.hdf5", n_per_task=1)
    with pytest.raises(DatasetError, match="has no obs/rgb"):
        mode.DemoDataset(path, ["rgb"])
    with pytest.raises(DatasetError, match="NaN"):
        mode.write_demos(tmp_path / "nan.hdf5", [{"actions": np.full((3, 2), np.nan), "obs": {}}])
    with pytest.raises(DatasetError, match="has 2 steps"):
        mode.write_demos(tmp_path / "bad.hdf5", [{"actions": np.zeros((3, 2)),
                                                 "obs": {"state": np.zeros((2, 1))}}])
    assert not (tmp_path / "bad.hdf5").exists()


def test_normalisation_statistics_and_round_trip(tmp_path):
    path = make_file(tmp_path / "d.hdf5", n_per_task=2)
    ds = mode.DemoDataset(path, ["state"])
    stats = mode.NormStats.compute(ds, ["state"])
    eps = synthetic_episodes(n_per_task=2)
    acts = np.concatenate([e["actions"] for e in eps])
    states = np.concatenate([e["obs"]["state"] for e in eps])
    np.testing.assert_allclose(stats.action_min, acts.min(0), rtol=1e-6)
    np.testing.assert_allclose(stats.action_max, acts.max(0), rtol=1e-6)
    np.testing.assert_allclose(stats.state_mean["state"], states.mean(0), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(stats.state_std["state"], states.std(0), rtol=1e-4)
    a = torch.from_numpy(acts)
    n = stats.normalize_actions(a)
    assert n.min() >= -1 - 1e-6 and n.max() <= 1 + 1e-6
    torch.testing.assert_close(stats.unnormalize_actions(n), a, atol=1e-5, rtol=1e-5)
    again = mode.NormStats.from_tensors(stats.to_tensors())
    torch.testing.assert_close(again.state_std["state"], stats.state_std["state"])
    with pytest.raises(KeyError, match="no normalisation statistics for state 'joints'"):
        stats.normalize_state("joints", torch.zeros(1, 6))
    with pytest.raises(ValueError, match="missing action.min"):
        mode.NormStats.from_tensors({"state.state.mean": torch.zeros(6)})


def test_reading_is_bounded_in_memory_for_a_large_image_file(tmp_path):
    """A ~300 MB image dataset is read window by window: the reader's peak resident memory grows
    by a small fraction of the file (so files larger than RAM work)."""
    import subprocess
    import sys

    import h5py
    import numpy as np
    path = tmp_path / "big.hdf5"
    T, size = 1000, 128
    with h5py.File(path, "w") as f:
        for i in range(6):
            g = f.create_group(f"data/demo_{i}")
            g.create_dataset("actions", data=np.zeros((T, 4), np.float32))
            g.create_dataset("obs/state", data=np.zeros((T, 8), np.float32))
            frames = g.create_dataset("obs/corner_image", (T, size, size, 3), np.uint8,
                                      chunks=(1, size, size, 3))
            for start in range(0, T, 100):
                frames[start:start + 100] = np.random.default_rng(start).integers(
                    0, 255, (100, size, size, 3), dtype=np.uint8)
    file_mb = path.stat().st_size / 2 ** 20
    assert file_mb > 250
    script = f"""
import mode
def hwm():
    for line in open('/proc/self/status'):
        if line.startswith('VmHWM:'):
            return float(line.split()[1]) / 1024
ds = mode.DemoDataset({str(path)!r}, ["state", "corner_image"], chunk=10)
ds[0]
before = hwm()
total = 0
for i in range(0, len(ds), 3):
    total += int(ds[i]["obs"]["corner_image"][0, 0, 0])
mode.NormStats.compute(ds, ["state"])
print(hwm() - before)
"""
    out = subprocess.run([sys.executable, "-c", script], cwd=tmp_path, capture_output=True,
                         text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    growth = float(out.stdout.strip().splitlines()[-1])
    assert growth < 0.15 * file_mb, (growth, file_mb)


def test_min_max_state_normalisation(tmp_path):
    eps = [{"actions": np.zeros((3, 1), np.float32),
            "obs": {"state": np.array([[0.0, 10.0], [2.0, 10.0], [4.0, 10.0]], np.float32)},
            "instruction": "a"}]
    mode.write_demos(tmp_path / "d.hdf5", eps)
    stats = mode.NormStats.compute(mode.DemoDataset(tmp_path / "d.hdf5", ["state"]), ["state"])
    x = torch.tensor([[0.0, 10.0], [3.0, 10.0], [4.0, 10.0]])
    # [0, 4] -> [-1, 1]; a constant dimension maps to 0 (its half-range is clamped, not 0).
    out = stats.normalize_state("state", x, norm="min_max")
    torch.testing.assert_close(out, torch.tensor([[-1.0, 0.0], [0.5, 0.0], [1.0, 0.0]]))
    again = mode.NormStats.from_tensors(stats.to_tensors())
    torch.testing.assert_close(again.normalize_state("state", x, norm="min_max"), out)
    old = {k: v for k, v in stats.to_tensors().items() if not k.endswith((".min", ".max"))
           or k.startswith("action")}
    legacy = mode.NormStats.from_tensors(old)          # a checkpoint from before min / max
    legacy.normalize_state("state", x)                 # mean-std still works
    with pytest.raises(ValueError, match="needs the state's min / max"):
        legacy.normalize_state("state", x, norm="min_max")
    with pytest.raises(ValueError, match="'mean_std' or 'min_max'"):
        stats.normalize_state("state", x, norm="minmax")
