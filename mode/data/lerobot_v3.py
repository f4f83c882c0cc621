"""LeRobotDataset v3 folders read as mode's demonstrations: the windows DemoDataset gives, from
LeRobot's parquet files, PNG frames and mp4 videos (local folders only; no hub access).

Layout (LeRobot 0.4+, codebase_version "v3.0"):
  meta/info.json                      fps, features {key: {dtype, shape, names}}, data_path, video_path
  meta/stats.json                     {feature: {min, max, mean, std, count, q01..q99}}
  meta/tasks.parquet                  task_index and the task string (pandas' index column)
  meta/episodes/chunk-*/file-*.parquet  one row per episode: length, dataset_from_index,
                                      dataset_to_index, data/chunk_index, data/file_index,
                                      videos/<key>/{chunk_index, file_index, from_timestamp}
  data/chunk-*/file-*.parquet         one row per frame: action, observation.*, timestamp,
                                      frame_index, episode_index, index, task_index
  videos/<key>/chunk-*/file-*.mp4     several episodes per file, one after the other
Observation keys map to features by one rule (resolve_feature): a feature's own name; "state"
-> "observation.state"; "<camera>_image" (mode's camera keys) -> "observation.images.<camera>",
else "observation.<camera>" (so camera "image" reads LeRobot's singular "observation.image").
Each item's action chunk is the next `chunk` actions of its episode with LeRobot's padding rule
(past the episode's end the last action repeats; `action_is_pad` there is mode's action_mask 0),
and its instruction is the frame's task string. A video frame is the one whose presentation time
is nearest the frame's timestamp (plus its episode's offset in the file), within tolerance_s, as
LeRobot decodes it. Needs pyarrow (and PyAV for video keys): `pip install "mode[lerobot]"`.
"""

from __future__ import annotations

import io
import json
import os
from pathlib import Path
from typing import Any, Iterable

import numpy as np
import torch
from torch.utils.data import Dataset

from .hdf5 import DatasetError

CODEBASE_VERSION = "v3.0"
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"       # LeRobot's defaults
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"


def is_v3_dataset(path: str | Path) -> bool:
    return (Path(path) / "meta" / "info.json").is_file()


def _pyarrow():
    try:
        import pyarrow.parquet as pq
    except ImportError:
        raise ImportError("reading a LeRobot dataset needs pyarrow: "
                          "pip install \"mode[lerobot]\"") from None
    return pq


def read_parquet(path: Path, columns: list[str] | None = None):
    pq = _pyarrow()
    if not path.is_file():
        raise DatasetError(f"{path}: missing (the dataset is incomplete)")
    try:
        return pq.read_table(path, columns=columns, memory_map=True)
    except Exception as err:                      # pyarrow raises several types for bad files
        raise DatasetError(f"{path}: not a readable parquet file ({err})") from None


def to_numpy(column) -> np.ndarray:
    """An arrow column as numpy: [N] for scalars, [N, D] for LeRobot's fixed-size vectors."""
    import pyarrow as pa
    if pa.types.is_fixed_size_list(column.type):
        flat = column.flatten().to_numpy(zero_copy_only=False)
        return flat.reshape(len(column), column.type.list_size)
    if pa.types.is_list(column.type) or pa.types.is_large_list(column.type):
        return np.asarray(column.to_pylist(), dtype=np.float32)
    return column.to_numpy(zero_copy_only=False)


def read_json(path: Path) -> dict:
    if not path.is_file():
        raise DatasetError(f"{path}: missing (not a complete LeRobotDataset v3 folder)")
    try:
        return json.loads(path.read_text())
    except ValueError as err:
        raise DatasetError(f"{path}: not valid JSON ({err})") from None


def feature_name(key: str) -> str:
    """The v3 feature of a mode observation key, as mode writes it: "state" ->
    "observation.state", "<camera>_image" -> "observation.images.<camera>", k -> "observation.k"."""
    if key == "state":
        return "observation.state"
    if key.endswith("_image"):
        return f"observation.images.{key[: -len('_image')]}"
    return f"observation.{key}"


def obs_key(feature: str) -> str:
    """The mode observation key of a v3 feature (the inverse of feature_name; LeRobot's singular
    "observation.image" is camera "image")."""
    if feature == "observation.state":
        return "state"
    if feature.startswith("observation.images."):
        return feature[len("observation.images."):] + "_image"
    if feature == "observation.image":
        return "image_image"
    return feature[len("observation."):] if feature.startswith("observation.") else feature


def resolve_feature(key: str, features: dict) -> str:
    """The dataset feature an observation key reads (see the module docstring)."""
    candidates = [key, feature_name(key)]
    if key.endswith("_image"):
        candidates.append(f"observation.{key[: -len('_image')]}")
    candidates = list(dict.fromkeys(candidates + [f"observation.{key}"]))
    for name in candidates:
        if name in features:
            return name
    have = sorted(k for k in features if k.startswith("observation"))
    raise DatasetError(f"no feature for observation key {key!r} (tried {candidates}); the "
                       f"dataset has {have}")


def read_tasks(root: Path) -> list[str]:
    """Task strings by task_index."""
    table = read_parquet(root / "meta" / "tasks.parquet")
    names = [n for n in table.column_names if n != "task_index"]
    if "task_index" not in table.column_names or not names:
        raise DatasetError(f"{root / 'meta' / 'tasks.parquet'}: expected task_index and a task "
                           f"column, got {table.column_names}")
    column = "task" if "task" in names else names[0]     # pandas writes its index last
    by = dict(zip(table.column("task_index").to_pylist(), table.column(column).to_pylist()))
    if sorted(by) != list(range(len(by))):
        raise DatasetError(f"{root / 'meta' / 'tasks.parquet'}: task_index is not 0..{len(by) - 1}")
    return [str(by[i]) for i in range(len(by))]


def read_episodes(root: Path) -> list[dict]:
    files = sorted((root / "meta" / "episodes").glob("chunk-*/file-*.parquet"))
    if not files:
        raise DatasetError(f"{root / 'meta' / 'episodes'}: no episode files (incomplete dataset)")
    rows = []
    for f in files:
        table = read_parquet(f)
        keep = [n for n in table.column_names if not n.startswith("stats/")]
        rows += table.select(keep).to_pylist()
    rows.sort(key=lambda r: r["episode_index"])
    return rows


class LeRobotV3Dataset(Dataset):
    """Windows of one observation step and a chunk of the next `chunk` actions, as DemoDataset:
    {"actions" [chunk, A] float32, "action_mask" [chunk], "obs": {key: tensor}, "instruction",
    "goal_state"?}. States and actions are read into memory at open (they are small); frames are
    decoded per item, in the process that asks (each DataLoader worker opens its own files)."""

    def __init__(self, path: str | Path, obs_keys: list[str], chunk: int = 10,
                 goal_key: str | None = None, tolerance_s: float = 1e-4):
        root = Path(path)
        if not root.exists():
            hint = (" It looks like a hub repo id: mode reads local folders only; download it "
                    "first (e.g. `huggingface-cli download --repo-type dataset "
                    f"{path} --local-dir DIR`) and give DIR." if "/" in str(path) and
                    not str(path).startswith(("/", ".")) else "")
            raise DatasetError(f"{path}: no such dataset folder.{hint}")
        if chunk < 1:
            raise ValueError(f"chunk={chunk}: must be >= 1")
        self.path, self.root = str(root), root
        self.obs_keys, self.chunk, self.goal_key = list(obs_keys), chunk, goal_key
        self.tolerance_s = tolerance_s
        self.info = read_json(root / "meta" / "info.json")
        version = str(self.info.get("codebase_version", "?"))
        if not version.startswith("v3"):
            raise DatasetError(f"{root / 'meta' / 'info.json'}: codebase_version {version}; mode "
                               "reads v3 datasets (convert older ones with LeRobot's "
                               "convert_dataset_v21_to_v30)")
        self.features: dict = self.info.get("features") or {}
        if "action" not in self.features:
            raise DatasetError(f"{root / 'meta' / 'info.json'}: no 'action' feature")
        self.fps = float(self.info["fps"])
        self.feature_of = {k: resolve_feature(k, self.features)
                           for k in self.obs_keys + ([goal_key] if goal_key else [])}
        self.tasks = read_tasks(root)
        self.episodes = read_episodes(root)
        self._load_frames()
        self.lengths: dict[str, int] = {}
        self.instructions: dict[str, str] = {}
        self.bounds: dict[str, tuple[int, int]] = {}
        self.episode_of: dict[str, dict] = {}          # the episode's metadata row, by name
        self.index: list[tuple[str, int]] = []
        for ep in self.episodes:
            start, stop = int(ep["dataset_from_index"]), int(ep["dataset_to_index"])
            name = f"episode_{int(ep['episode_index']):06d}"
            if stop - start != int(ep["length"]) or start < 0 or stop > len(self.row_of):
                raise DatasetError(f"{root}: episode {ep['episode_index']} spans frames "
                                   f"{start}..{stop} but has length {ep['length']} (the dataset "
                                   f"has {len(self.row_of)} frames)")
            rows = self.row_of[start:stop]
            if (rows < 0).any() or (self.columns["episode_index"][rows] != ep["episode_index"]).any():
                raise DatasetError(f"{root}: the data files do not hold episode "
                                   f"{ep['episode_index']}'s frames {start}..{stop}")
            if stop == start:
                continue
            task = int(self.columns["task_index"][rows[0]])
            if not 0 <= task < len(self.tasks):
                raise DatasetError(f"{root}: episode {ep['episode_index']} has task_index {task}, "
                                   f"outside meta/tasks.parquet's {len(self.tasks)} tasks")
            self.lengths[name], self.bounds[name] = stop - start, (start, stop)
            self.episode_of[name] = ep
            self.instructions[name] = self.tasks[task]
            self.index.extend((name, t) for t in range(stop - start))
        if not self.index:
            raise DatasetError(f"{root}: the dataset is empty (no frames)")
        self.action_dim = int(self.columns["action"].shape[1])
        self._pid, self._videos = os.getpid(), {}
        first = self.index[0][0]
        self.obs_shapes = {k: tuple(self._obs(k, first, 0).shape) for k in self.obs_keys}

    # ---- frames -----------------------------------------------------------------------------
    def _load_frames(self) -> None:
        """Numeric columns of every data file into memory; image columns kept as arrow arrays
        (decoded per item). row_of[global index] -> row in the concatenated columns."""
        numeric = {"action", "index", "episode_index", "task_index", "timestamp"} | {
            f for f in self.feature_of.values() if self.features[f]["dtype"] not in ("image", "video")}
        images = [f for f in self.feature_of.values() if self.features[f]["dtype"] == "image"]
        files = sorted({(int(e["data/chunk_index"]), int(e["data/file_index"]))
                        for e in self.episodes})
        template = self.info.get("data_path") or DATA_PATH
        parts: dict[str, list] = {k: [] for k in numeric}
        self.images: dict[str, list] = {k: [] for k in images}
        sizes = []
        for chunk_index, file_index in files:
            path = self.root / template.format(chunk_index=chunk_index, file_index=file_index)
            table = read_parquet(path)
            missing = sorted((numeric | set(images)) - set(table.column_names))
            if missing:
                raise DatasetError(f"{path}: no column(s) {missing}; it has {table.column_names}")
            for k in numeric:
                parts[k].append(to_numpy(table.column(k).combine_chunks()))
            for k in images:
                self.images[k].append(table.column(k).combine_chunks())
            sizes.append(table.num_rows)
        self.columns = {k: np.concatenate(v) for k, v in parts.items()}
        if not np.isfinite(self.columns["action"]).all():
            raise DatasetError(f"{self.root}: the actions contain NaN or inf")
        # An image is read from the file its row came from: (file, row in that file) per row.
        self._image_rows = np.concatenate(
            [np.stack([np.full(n, i), np.arange(n)], 1) for i, n in enumerate(sizes)])
        index = self.columns["index"].astype(np.int64)
        if len(index) == 0 or index.min() < 0:
            raise DatasetError(f"{self.root}: the data files hold no frames or negative indices")
        self.row_of = np.full(int(index.max()) + 1, -1, dtype=np.int64)
        self.row_of[index] = np.arange(len(index))

    def _image(self, feature: str, row: int) -> np.ndarray:
        from PIL import Image
        f, r = self._image_rows[row]
        value = self.images[feature][f][int(r)].as_py()
        data = value.get("bytes") if isinstance(value, dict) else None
        if data is None:
            rel = value.get("path") if isinstance(value, dict) else None
            if not rel or not (self.root / rel).is_file():
                raise DatasetError(f"{self.root}: frame {row} of {feature} has no bytes and no file")
            data = (self.root / rel).read_bytes()
        try:
            return np.asarray(Image.open(io.BytesIO(data)).convert("RGB"))
        except OSError as err:
            raise DatasetError(f"{self.root}: frame {row} of {feature} is not a readable image "
                               f"({err})") from None

    def _video_frame(self, feature: str, name: str, row: int) -> np.ndarray:
        ep = self.episode_of[name]
        template = self.info.get("video_path")
        if not template:
            raise DatasetError(f"{self.root / 'meta' / 'info.json'}: {feature} is a video "
                               "feature but there is no video_path")
        path = self.root / template.format(video_key=feature,
                                           chunk_index=int(ep[f"videos/{feature}/chunk_index"]),
                                           file_index=int(ep[f"videos/{feature}/file_index"]))
        ts = float(ep[f"videos/{feature}/from_timestamp"]) + float(self.columns["timestamp"][row])
        return decode_frame(path, ts, self.tolerance_s, self._video(path))

    def _video(self, path: Path):
        if self._pid != os.getpid():        # a forked worker must not use its parent's decoder
            self._pid, self._videos = os.getpid(), {}
        if path not in self._videos:
            try:
                import av
            except ImportError:
                raise ImportError("video features need PyAV: pip install \"mode[lerobot]\"") from None
            if not path.is_file():
                raise DatasetError(f"{path}: missing (the dataset is incomplete)")
            try:
                self._videos[path] = av.open(str(path))
            except Exception as err:        # PyAV's errors subclass several bases
                raise DatasetError(f"{path}: not a readable video ({err})") from None
        return self._videos[path]

    def _obs(self, key: str, name: str, t: int) -> np.ndarray:
        feature = self.feature_of[key]
        start, _ = self.bounds[name]
        row = int(self.row_of[start + t])
        kind = self.features[feature]["dtype"]
        if kind == "image":
            return self._image(feature, row)
        if kind == "video":
            return self._video_frame(feature, name, row)
        return self.columns[feature][row]

    # ---- the DemoDataset interface ----------------------------------------------------------
    def __len__(self) -> int:
        return len(self.index)

    def __getstate__(self) -> dict:
        return {**self.__dict__, "_videos": {}}

    def __getitem__(self, i: int) -> dict[str, Any]:
        name, t = self.index[i]
        start, stop = self.bounds[name]
        rows = self.row_of[start + t: min(start + t + self.chunk, stop)]
        actions = self.columns["action"][rows].astype(np.float32)
        mask = np.zeros(self.chunk, dtype=np.float32)
        mask[: len(rows)] = 1.0                 # LeRobot's action_is_pad is the complement
        if len(rows) < self.chunk:
            actions = np.concatenate([actions, np.repeat(actions[-1:], self.chunk - len(rows), 0)])
        item = {"actions": torch.from_numpy(actions), "action_mask": torch.from_numpy(mask),
                "obs": {k: torch.from_numpy(np.array(self._obs(k, name, t)))
                        for k in self.obs_keys},
                "instruction": self.instructions[name]}
        if self.goal_key:
            item["goal_state"] = torch.from_numpy(
                np.asarray(self._obs(self.goal_key, name, stop - start - 1), dtype=np.float32))
        return item

    def iter_arrays(self, key: str) -> Iterable[np.ndarray]:
        """One array per episode ("actions" or a state key), for statistics."""
        column = self.columns["action" if key == "actions" else self.feature_of[key]]
        for start, stop in self.bounds.values():
            yield column[self.row_of[start:stop]].astype(np.float64)

    def lerobot_stats(self) -> dict:
        """meta/stats.json as LeRobot wrote it ({} when the dataset has none)."""
        path = self.root / "meta" / "stats.json"
        return read_json(path) if path.is_file() else {}


def decode_frame(path: Path, ts: float, tolerance_s: float, container) -> np.ndarray:
    """The [H, W, 3] uint8 frame of `container` presented nearest `ts` seconds: seek to the key
    frame before it, decode forward, take the nearest presentation time (LeRobot's rule)."""
    stream = container.streams.video[0]
    base = float(stream.time_base)
    container.seek(max(int(ts / base), 0), stream=stream, backward=True, any_frame=False)
    best, best_dt = None, float("inf")
    for frame in container.decode(stream):
        t = float(frame.pts * base)
        if abs(t - ts) < best_dt:
            best, best_dt = frame, abs(t - ts)
        if t >= ts:
            break
    if best is None or best_dt > tolerance_s:
        raise DatasetError(f"{path}: no frame within {tolerance_s} s of {ts:.4f} s (nearest "
                           f"{'none' if best is None else f'{best_dt:.4f} s away'}); the video "
                           "and the data's timestamps disagree")
    return best.to_ndarray(format="rgb24")
