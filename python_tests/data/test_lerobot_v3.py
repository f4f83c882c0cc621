"""LeRobotDataset v3: the reader against datasets written by LeRobot's own writer (fixtures made
by python_tests/fixtures/lerobot_v3/make_fixtures.py with lerobot-dataset 0.4.4), the writer and
the HDF5 <-> v3 round trip, and training on a v3 copy equal to training on its HDF5 original."""

import json
import shutil
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch

pytest.importorskip("pyarrow")
import mode  # noqa: E402
from mode.cli import main  # noqa: E402
from mode.data import DatasetError, LeRobotV3Dataset, NormStats, open_dataset  # noqa: E402
from mode.data.lerobot_v3_writer import hdf5_to_v3, v3_to_hdf5  # noqa: E402
from mode.train import Trainer, prepare_run  # noqa: E402
from policy_fixtures import make_file  # noqa: E402

FIXTURES = Path(__file__).resolve().parents[1] / "fixtures" / "lerobot_v3"
EXPECTED = np.load(FIXTURES / "expected.npz")
STARTS = np.concatenate([[0], np.cumsum(EXPECTED["lengths"])])


def window(i: int, chunk: int) -> tuple[np.ndarray, list[float]]:
    """Hand-made expectation: frame i's next `chunk` actions within its episode, the last
    repeated past the end, and the mask (1 = real)."""
    e = int(np.searchsorted(STARTS, i, side="right") - 1)
    stop = STARTS[e + 1]
    rows = list(range(i, min(i + chunk, stop)))
    rows += [stop - 1] * (chunk - len(rows))
    mask = [1.0] * min(chunk, stop - i) + [0.0] * (chunk - min(chunk, stop - i))
    return EXPECTED["action"][rows], mask


@pytest.mark.parametrize("variant", ["state", "image", "video"])
def test_reader_gives_the_written_frames_windows_and_tasks(variant):
    keys = ["state"] + ([] if variant == "state" else ["cam_image"])
    ds = open_dataset(FIXTURES / variant, keys, chunk=4, goal_key="state")
    assert isinstance(ds, LeRobotV3Dataset) and len(ds) == 12 and ds.action_dim == 2
    assert list(ds.lengths.values()) == EXPECTED["lengths"].tolist()
    assert list(ds.instructions.values()) == EXPECTED["tasks"].tolist()
    assert ds.feature_of == {"state": "observation.state", **(
        {} if variant == "state" else {"cam_image": "observation.images.cam"})}
    for i in range(12):
        item = ds[i]
        actions, mask = window(i, 4)
        np.testing.assert_array_equal(item["actions"].numpy(), actions)
        assert item["action_mask"].tolist() == mask
        np.testing.assert_array_equal(item["obs"]["state"].numpy(), EXPECTED["state"][i])
        e = int(np.searchsorted(STARTS, i, side="right") - 1)
        np.testing.assert_array_equal(item["goal_state"].numpy(), EXPECTED["state"][STARTS[e + 1] - 1])
        assert item["instruction"] == EXPECTED["tasks"][e]
        if variant == "image":                     # PNG in the parquet: lossless
            np.testing.assert_array_equal(item["obs"]["cam_image"].numpy(), EXPECTED["image"][i])
        if variant == "video":                     # AV1: lossy, and the right frame of 12
            img = item["obs"]["cam_image"].numpy().astype(int)
            err = np.abs(img[None] - EXPECTED["image"].astype(int)).mean(axis=(1, 2, 3))
            assert err[i] < 5 and err[i] == err.min()


def test_lerobot_stats_become_the_norm_stats_mode_computes():
    ds = open_dataset(FIXTURES / "state", ["state"], chunk=4)
    computed = NormStats.compute(ds, ["state"])
    from_meta = NormStats.from_lerobot(ds.lerobot_stats(), {"state": "observation.state"})
    torch.testing.assert_close(from_meta.action_min, computed.action_min)
    torch.testing.assert_close(from_meta.action_max, computed.action_max)
    torch.testing.assert_close(from_meta.state_mean["state"], computed.state_mean["state"])
    torch.testing.assert_close(from_meta.state_std["state"], computed.state_std["state"])
    torch.testing.assert_close(computed.action_min, torch.from_numpy(EXPECTED["action"].min(0)))


def copy(tmp_path, variant="state") -> Path:
    return Path(shutil.copytree(FIXTURES / variant, tmp_path / variant))


@pytest.mark.parametrize("damage, message", [
    (lambda r: (r / "meta" / "info.json").unlink(), r"meta/info.json: missing"),
    (lambda r: (r / "meta" / "info.json").write_text("{"), r"info.json: not valid JSON"),
    (lambda r: (r / "data" / "chunk-000" / "file-000.parquet").write_bytes(b"PAR1 junk"),
     r"file-000.parquet: not a readable parquet file"),
    (lambda r: (r / "meta" / "tasks.parquet").unlink(), r"tasks.parquet: missing"),
    (lambda r: shutil.rmtree(r / "meta" / "episodes"), r"no episode files"),
    (lambda r: (r / "meta" / "info.json").write_text(json.dumps(
        {**json.loads((r / "meta" / "info.json").read_text()), "codebase_version": "v2.1"})),
     r"codebase_version v2.1"),
])
def test_a_corrupt_or_incomplete_dataset_names_the_file(tmp_path, damage, message):
    root = copy(tmp_path)
    damage(root)
    with pytest.raises(DatasetError, match=message):
        open_dataset(root, ["state"], chunk=4)


def test_a_missing_video_file_is_named(tmp_path):
    root = copy(tmp_path, "video")
    (root / "videos" / "observation.images.cam" / "chunk-000" / "file-000.mp4").unlink()
    with pytest.raises(DatasetError, match=r"file-000.mp4: missing"):
        open_dataset(root, ["state", "cam_image"], chunk=4)


def test_hub_ids_and_unknown_keys_are_refused_clearly(tmp_path):
    with pytest.raises(DatasetError, match="hub repo id: mode reads local folders only"):
        open_dataset("lerobot/libero_10", ["state"])
    with pytest.raises(DatasetError, match=r"no feature for observation key 'wrist_image'.*"
                                           r"observation.state"):
        open_dataset(FIXTURES / "state", ["state", "wrist_image"])
    (tmp_path / "plain").mkdir()
    with pytest.raises(DatasetError, match="without meta/info.json"):
        open_dataset(tmp_path / "plain", ["state"])


def dump(path) -> dict:
    out = {}
    with h5py.File(path) as f:
        def visit(name, obj):
            if isinstance(obj, h5py.Dataset):
                out[name] = (str(obj.dtype), obj[()])
            out[name + "@attrs"] = {k: (v.tolist() if hasattr(v, "tolist") else v)
                                   for k, v in obj.attrs.items()}
        f.visititems(visit)
        out["data@attrs"] = dict(f["data"].attrs)
    return out


def test_hdf5_to_v3_to_hdf5_is_lossless(tmp_path):
    rng = np.random.default_rng(0)
    eps = [{"actions": rng.standard_normal((T, 4)).astype(np.float32),
            "obs": {"state": rng.standard_normal((T, 6)),              # float64 stays float64
                    "corner_image": rng.integers(0, 255, (T, 16, 16, 3), dtype=np.uint8)},
            "instruction": text, "seed": 10 + i, "task": "push-v3"}
           for i, (T, text) in enumerate([(7, "push"), (3, "reach"), (5, "push")])]
    mode.write_demos(tmp_path / "a.hdf5", eps, attrs={"env_args": {"env": "mw"}})
    assert main(["convert", str(tmp_path / "a.hdf5"), str(tmp_path / "v3"), "--fps", "80"]) == 0
    info = json.loads((tmp_path / "v3" / "meta" / "info.json").read_text())
    assert info["total_frames"] == 15 and info["total_tasks"] == 2 and info["fps"] == 80
    assert info["features"]["observation.images.corner"]["dtype"] == "image"
    assert main(["convert", str(tmp_path / "v3"), str(tmp_path / "b.hdf5")]) == 0
    a, b = dump(tmp_path / "a.hdf5"), dump(tmp_path / "b.hdf5")
    assert sorted(a) == sorted(b)
    for key, value in a.items():
        if key.endswith("@attrs"):
            assert value == b[key], key
        else:
            assert value[0] == b[key][0] and np.array_equal(value[1], b[key][1]), key


def test_convert_needs_the_control_rate(tmp_path):
    data = make_file(tmp_path / "d.hdf5", n_per_task=1)
    with pytest.raises(SystemExit, match="--fps is required"):
        main(["convert", data, str(tmp_path / "v3")])


def test_video_export_reads_back_near_the_frames(tmp_path):
    pytest.importorskip("av")
    frames = EXPECTED["image"][:8]
    eps = [{"actions": np.zeros((8, 2), np.float32), "obs": {"cam_image": frames},
            "instruction": "look"}]
    mode.write_demos(tmp_path / "a.hdf5", eps)
    hdf5_to_v3(tmp_path / "a.hdf5", tmp_path / "v3", fps=10, video=True)
    ds = open_dataset(tmp_path / "v3", ["cam_image"], chunk=2)
    for i in range(8):
        err = np.abs(ds[i]["obs"]["cam_image"].numpy().astype(int)[None] -
                     frames.astype(int)).mean(axis=(1, 2, 3))
        assert err[i] < 5 and err[i] == err.min()


def test_training_on_the_v3_copy_equals_training_on_the_hdf5(tmp_path):
    data = make_file(tmp_path / "d.hdf5", n_per_task=2, length=(12, 16))
    hdf5_to_v3(data, tmp_path / "v3", fps=20)
    tiny = {"embed_dim": 32, "n_layers": 2, "n_heads": 4, "task_dim": 16, "batch_size": 8,
            "steps": 4, "progress": False}
    losses = []
    for name, source in (("h5", data), ("v3", str(tmp_path / "v3"))):
        run = prepare_run(source, tmp_path / name, chunk=5, overrides=tiny)
        history = Trainer(run.policy, run.dataset, run.train_config, tmp_path / name).fit()
        losses.append([h["loss"] for h in history])
    assert losses[0] == losses[1] and len(losses[0]) == 4


def test_v3_to_hdf5_of_a_lerobot_written_dataset(tmp_path):
    v3_to_hdf5(FIXTURES / "image", tmp_path / "x.hdf5")
    ds = mode.DemoDataset(tmp_path / "x.hdf5", ["state", "cam_image"], chunk=4)
    assert list(ds.lengths.values()) == EXPECTED["lengths"].tolist()
    np.testing.assert_array_equal(ds[6]["obs"]["cam_image"].numpy(), EXPECTED["image"][6])
    assert ds[5]["instruction"] == EXPECTED["tasks"][1]


def test_lerobot_min_max_stats_and_a_min_max_policy(tmp_path):
    ds = open_dataset(FIXTURES / "state", ["state"], chunk=4)
    from_meta = NormStats.from_lerobot(ds.lerobot_stats(), {"state": "observation.state"})
    torch.testing.assert_close(from_meta.state_min["state"],
                               torch.from_numpy(EXPECTED["state"].min(0)))
    run = prepare_run(str(FIXTURES / "state"), tmp_path / "run", chunk=4,
                      overrides={"embed_dim": 32, "n_layers": 2, "n_heads": 4, "task_dim": 16,
                                 "state_norm": "min_max", "steps": 2, "progress": False})
    policy = run.policy
    assert policy.config.state_norm == "min_max"
    assert policy.config.task_names == EXPECTED["tasks"][:2].tolist()
    state = torch.from_numpy(EXPECTED["state"][:1])
    lo, hi = state.new_tensor(EXPECTED["state"].min(0)), state.new_tensor(EXPECTED["state"].max(0))
    torch.testing.assert_close(policy._state({"observation.state": state}, "observation.state"),
                               2 * (state - lo) / (hi - lo) - 1)
    policy.save_pretrained(tmp_path / "saved")
    again = mode.MoDEPolicy.from_pretrained(tmp_path / "saved")
    obs = {"observation.state": state, "task_index": torch.tensor([1])}
    noise = torch.randn(1, 4, 2)
    torch.testing.assert_close(again.predict_action_chunk(obs, noise=noise),
                               policy.predict_action_chunk(obs, noise=noise))
