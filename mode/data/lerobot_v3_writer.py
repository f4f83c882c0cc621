"""Write LeRobotDataset v3 folders, and convert mode's HDF5 demonstrations to v3 and back.

The writer produces the files LeRobot 0.4+ writes (see mode.data.lerobot_v3 for the layout):
info.json, stats.json (min, max, mean, std, count and the q01..q99 quantiles per feature; image
statistics per channel in [0, 1], as LeRobot computes them), tasks.parquet, the episodes parquet
(with per-episode statistics) and the data parquet files, rolled over at
data_files_size_in_mb. Cameras are stored as PNG frames inside the parquet (lossless; LeRobot's
"image" dtype) or, with video=True, as AV1 mp4 files (LeRobot's "video" dtype; lossy, frames at
least 64 pixels a side, as SVT-AV1 needs).

Key names, HDF5 -> v3: "state" -> "observation.state", "<camera>_image" ->
"observation.images.<camera>", any other observation key k -> "observation.<k>"; "actions" ->
"action". v3 -> HDF5 inverts it. What v3 has no field for travels in mode's own columns, so
that HDF5 -> v3 -> HDF5 is lossless: each episode's HDF5 attributes (seed, task, ...) in the
episodes parquet column "mode/attrs" (JSON), the file's attributes in info.json["mode"].
"""

from __future__ import annotations

import io
import json
import os
import shutil
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from .hdf5 import DatasetError, write_demos
from .lerobot_v3 import (CODEBASE_VERSION, DATA_PATH, VIDEO_PATH, LeRobotV3Dataset, _pyarrow,
                         feature_name, obs_key, read_json)

EPISODES_PATH = "meta/episodes/chunk-000/file-000.parquet"
CHUNKS_SIZE, DATA_FILES_MB, VIDEO_FILES_MB = 1000, 100, 200
QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)


# LeRobot's bookkeeping columns of every frame, with their dtypes.
INDEX_COLUMNS = {"timestamp": "float32", "frame_index": "int64", "episode_index": "int64",
                 "index": "int64", "task_index": "int64"}


def plain(value: Any) -> Any:
    """A numpy scalar (as h5py returns attributes) as the Python value JSON can hold."""
    return value.item() if isinstance(value, np.generic) else value


def is_camera(value: np.ndarray) -> bool:
    return value.dtype == np.uint8 and value.ndim == 4 and value.shape[-1] == 3


def feature_stats(x: np.ndarray, image: bool) -> dict[str, list]:
    """LeRobot's statistics of one feature over frames x [N, ...]: per channel for images
    ([3, 1, 1], values in [0, 1]), per dimension otherwise."""
    if image:
        x = x.astype(np.float64).transpose(0, 3, 1, 2).reshape(len(x), 3, -1) / 255.0
        axes, shape = (0, 2), (3, 1, 1)
    else:
        x = x.astype(np.float64).reshape(len(x), -1)
        axes, shape = (0,), (x.shape[1],)
    out = {"min": x.min(axis=axes), "max": x.max(axis=axes), "mean": x.mean(axis=axes),
           "std": x.std(axis=axes)}
    moved = np.moveaxis(x, 1, -1).reshape(-1, shape[0]) if image else x
    for q in QUANTILES:
        out[f"q{round(q * 100):02d}"] = np.quantile(moved, q, axis=0)
    stats = {k: v.reshape(shape).tolist() for k, v in out.items()}
    stats["count"] = [len(x)]
    return stats


def merge_stats(parts: list[tuple[dict, int]]) -> dict:
    """Dataset statistics from per-episode ones (count-weighted means and variances; min/max
    exact; quantiles count-weighted means of the episodes', as LeRobot aggregates them)."""
    n = np.array([c for _, c in parts], dtype=np.float64)
    out = {}
    for key in parts[0][0]:
        values = [np.asarray(s[key], dtype=np.float64) for s, _ in parts]
        w = n.reshape(-1, *([1] * values[0].ndim))
        if key == "min":
            out[key] = np.min(values, axis=0)
        elif key == "max":
            out[key] = np.max(values, axis=0)
        elif key == "count":
            out[key] = np.array([n.sum()])
        elif key == "std":
            means = np.stack([np.asarray(s["mean"]) for s, _ in parts])
            mean = (w * means).sum(0) / n.sum()
            var = (w * (np.stack(values) ** 2 + (means - mean) ** 2)).sum(0) / n.sum()
            out[key] = np.sqrt(var)
        else:
            out[key] = (w * np.stack(values)).sum(0) / n.sum()
    return {k: (v.astype(np.int64) if k == "count" else v).tolist() for k, v in out.items()}


def png(frame: np.ndarray) -> bytes:
    from PIL import Image
    buf = io.BytesIO()
    Image.fromarray(frame).save(buf, format="PNG")
    return buf.getvalue()


class VideoWriter:
    """One camera's mp4 (AV1 via SVT-AV1, yuv420p), episodes appended one after the other."""

    def __init__(self, path: Path, fps: int, height: int, width: int):
        import av
        if min(height, width) < 64 or height % 2 or width % 2:
            raise ValueError(f"video frames of {height}x{width}: SVT-AV1 needs even sizes of at "
                             "least 64 (store images instead: video=False)")
        path.parent.mkdir(parents=True, exist_ok=True)
        self.container = av.open(str(path), "w")
        self.stream = self.container.add_stream("libsvtav1", rate=fps)
        self.stream.width, self.stream.height, self.stream.pix_fmt = width, height, "yuv420p"
        self.frames = 0

    def add(self, frames: np.ndarray) -> None:
        import av
        for f in frames:
            for packet in self.stream.encode(av.VideoFrame.from_ndarray(f, format="rgb24")):
                self.container.mux(packet)
        self.frames += len(frames)

    def close(self) -> None:
        for packet in self.stream.encode():
            self.container.mux(packet)
        self.container.close()


def tasks_table(tasks: dict[str, int]):
    """meta/tasks.parquet as pandas writes LeRobot's tasks frame: task_index, and the task
    strings as the frame's index (LeRobot reads a task as `tasks.iloc[i].name`)."""
    import pyarrow as pa
    pandas = {"index_columns": ["__index_level_0__"],
              "column_indexes": [{"name": None, "field_name": None, "pandas_type": "unicode",
                                  "numpy_type": "str", "metadata": {"encoding": "UTF-8"}}],
              "columns": [{"name": "task_index", "field_name": "task_index",
                           "pandas_type": "int64", "numpy_type": "int64", "metadata": None},
                          {"name": None, "field_name": "__index_level_0__",
                           "pandas_type": "object", "numpy_type": "str", "metadata": None}],
              "attributes": {}, "creator": {"library": "pyarrow", "version": pa.__version__}}
    table = pa.table({"task_index": pa.array(list(tasks.values()), pa.int64()),
                      "__index_level_0__": pa.array(list(tasks), pa.large_string())})
    return table.replace_schema_metadata({b"pandas": json.dumps(pandas).encode()})


def write_v3(root: str | Path, episodes: Iterable[dict[str, Any]], fps: int,
             robot_type: str | None = None, video: bool = False,
             extra_info: dict[str, Any] | None = None,
             data_files_size_in_mb: float = DATA_FILES_MB) -> int:
    """Write episodes {"actions" [T, A], "obs": {key: [T, ...]}, "instruction": str, other
    scalar attributes...} (write_demos's form) as a v3 folder at `root`, atomically (written
    beside it, then renamed). Returns the number of episodes."""
    pq = _pyarrow()
    import pyarrow as pa
    root = Path(root)
    tmp = root.with_name(root.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    (tmp / "meta").mkdir(parents=True)
    tasks: dict[str, int] = {}
    features: dict[str, dict] | None = None
    cameras: list[str] = []
    episode_rows, ep_stats = [], []
    writer, file_index, file_bytes, total = None, 0, 0.0, 0
    videos: dict[str, VideoWriter] = {}
    for e, ep in enumerate(episodes):
        actions = np.asarray(ep["actions"], dtype=np.float32)
        if actions.ndim != 2 or len(actions) == 0 or not np.isfinite(actions).all():
            raise DatasetError(f"episode {e}: actions must be finite [T > 0, action_dim], got "
                               f"{actions.shape}")
        T = len(actions)
        obs = {feature_name(k): np.asarray(v) for k, v in ep["obs"].items()}
        if any(len(v) != T for v in obs.values()):
            raise DatasetError(f"episode {e}: observations and actions differ in length")
        if features is None:
            features = {"action": {"dtype": "float32", "shape": [actions.shape[1]], "names": None}}
            for name, v in obs.items():
                if is_camera(v):
                    cameras.append(name)
                    features[name] = {"dtype": "video" if video else "image",
                                      "shape": list(v.shape[1:]),
                                      "names": ["height", "width", "channels"]}
                else:
                    features[name] = {"dtype": str(v.dtype), "shape": list(v.shape[1:]) or [1],
                                      "names": None}
        instruction = str(ep.get("instruction", ""))
        task = tasks.setdefault(instruction, len(tasks))
        columns: dict[str, Any] = {"action": pa.array(list(actions), pa.list_(pa.float32(), actions.shape[1]))}
        for name, v in obs.items():
            if name in cameras:
                if video:
                    if name not in videos:
                        path = tmp / VIDEO_PATH.format(video_key=name, chunk_index=0, file_index=0)
                        videos[name] = VideoWriter(path, fps, v.shape[1], v.shape[2])
                    continue
                columns[name] = pa.array([{"bytes": png(f), "path": None} for f in v],
                                         pa.struct([("bytes", pa.binary()), ("path", pa.string())]))
            else:
                flat = v.reshape(T, -1)
                arrow = pa.from_numpy_dtype(flat.dtype)
                columns[name] = pa.array(list(flat), pa.list_(arrow, flat.shape[1]))
        columns["timestamp"] = pa.array(np.arange(T, dtype=np.float32) / np.float32(fps))
        columns["frame_index"] = pa.array(np.arange(T, dtype=np.int64))
        columns["episode_index"] = pa.array(np.full(T, e, dtype=np.int64))
        columns["index"] = pa.array(np.arange(total, total + T, dtype=np.int64))
        columns["task_index"] = pa.array(np.full(T, task, dtype=np.int64))
        table = pa.table(columns)
        if writer is not None and file_bytes > data_files_size_in_mb * 1024 ** 2:
            writer.close()
            writer, file_index, file_bytes = None, file_index + 1, 0.0
        if writer is None:
            path = tmp / DATA_PATH.format(chunk_index=file_index // CHUNKS_SIZE,
                                          file_index=file_index % CHUNKS_SIZE)
            path.parent.mkdir(parents=True, exist_ok=True)
            writer = pq.ParquetWriter(path, table.schema)
        writer.write_table(table)
        file_bytes += table.nbytes
        stats = {"action": feature_stats(actions, False)}
        row: dict[str, Any] = {"episode_index": e, "tasks": [instruction], "length": T,
                               "data/chunk_index": file_index // CHUNKS_SIZE,
                               "data/file_index": file_index % CHUNKS_SIZE,
                               "dataset_from_index": total, "dataset_to_index": total + T}
        for name, v in obs.items():
            stats[name] = feature_stats(v, name in cameras)
            if name in videos:
                start = videos[name].frames / fps
                videos[name].add(v)
                row.update({f"videos/{name}/chunk_index": 0, f"videos/{name}/file_index": 0,
                            f"videos/{name}/from_timestamp": start,
                            f"videos/{name}/to_timestamp": start + T / fps})
        for name in INDEX_COLUMNS:
            stats[name] = feature_stats(columns[name].to_numpy().reshape(T, 1), False)
        for name, s in stats.items():
            row.update({f"stats/{name}/{k}": v for k, v in s.items()})
        attrs = {k: plain(v) for k, v in ep.items() if k not in ("actions", "obs", "instruction")}
        row["mode/attrs"] = json.dumps(attrs)
        row["meta/episodes/chunk_index"], row["meta/episodes/file_index"] = 0, 0
        episode_rows.append(row)
        ep_stats.append((stats, T))
        total += T
    if writer is None:
        shutil.rmtree(tmp)
        raise DatasetError("no episodes to write")
    writer.close()
    for v in videos.values():
        v.close()
    for f, spec in features.items():
        if spec["dtype"] == "video":
            h, w, _ = spec["shape"]
            spec["info"] = {"video.height": h, "video.width": w, "video.codec": "av1",
                            "video.pix_fmt": "yuv420p", "video.is_depth_map": False,
                            "video.fps": fps, "video.channels": 3, "has_audio": False}
    for name, dtype in INDEX_COLUMNS.items():
        features[name] = {"dtype": dtype, "shape": [1], "names": None}
    n = len(episode_rows)
    info = {"codebase_version": CODEBASE_VERSION, "robot_type": robot_type, "total_episodes": n,
            "total_frames": total, "total_tasks": len(tasks), "chunks_size": CHUNKS_SIZE,
            "data_files_size_in_mb": int(data_files_size_in_mb) or 1,
            "video_files_size_in_mb": VIDEO_FILES_MB, "fps": fps, "splits": {"train": f"0:{n}"},
            "data_path": DATA_PATH, "video_path": VIDEO_PATH if videos else None,
            "features": features}
    if extra_info:
        info["mode"] = extra_info
    (tmp / "meta" / "info.json").write_text(json.dumps(info, indent=4))
    (tmp / "meta" / "stats.json").write_text(json.dumps(
        {name: merge_stats([(s[name], c) for s, c in ep_stats]) for name in ep_stats[0][0]},
        indent=4))
    pq.write_table(tasks_table(tasks), tmp / "meta" / "tasks.parquet")
    (tmp / EPISODES_PATH).parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(pa.Table.from_pylist(episode_rows), tmp / EPISODES_PATH)
    if root.exists():
        old = root.with_name(root.name + ".old")
        shutil.rmtree(old, ignore_errors=True)
        os.replace(root, old)
        os.replace(tmp, root)
        shutil.rmtree(old)
    else:
        os.replace(tmp, root)
    return n


def hdf5_to_v3(src: str | Path, out: str | Path, fps: int, video: bool = False) -> int:
    """An HDF5 demonstration file (mode.write_demos / LIBERO layout) as a v3 folder."""
    import h5py
    from .hdf5 import demo_names, instruction_of
    with h5py.File(src, "r") as f:
        attrs = {k: plain(v) for k, v in f["data"].attrs.items() if k != "total"}

        def episodes():
            for name in demo_names(f):
                g = f["data"][name]
                ep = {k: plain(v) for k, v in g.attrs.items()
                      if k not in ("num_samples", "instruction")}
                yield {**ep, "actions": g["actions"][()], "instruction": instruction_of(f, name),
                       "obs": {k: g["obs"][k][()] for k in g["obs"]}}
        return write_v3(out, episodes(), fps=fps, video=video,
                        extra_info={"source": str(src), "hdf5_attrs": attrs})


def v3_to_hdf5(src: str | Path, out: str | Path) -> int:
    """A v3 folder as an HDF5 demonstration file (every feature; frames decoded)."""
    features = read_json(Path(src) / "meta" / "info.json").get("features") or {}
    data = LeRobotV3Dataset(src, [obs_key(f) for f in features if f.startswith("observation.")])

    def episodes():
        for name, (start, stop) in data.bounds.items():
            rows = data.row_of[start:stop]
            # The HDF5 attributes this writer kept in the episodes parquet (none from LeRobot's).
            ep = json.loads(data.episode_of[name].get("mode/attrs") or "{}")
            obs = {}
            for key in data.obs_keys:
                feature = data.feature_of[key]
                if data.features[feature]["dtype"] in ("image", "video"):
                    obs[key] = np.stack([data._obs(key, name, t) for t in range(stop - start)])
                else:
                    shape = data.features[feature]["shape"]
                    obs[key] = data.columns[feature][rows].reshape(len(rows), *shape)
            yield {**ep, "actions": data.columns["action"][rows], "obs": obs,
                   "instruction": data.instructions[name]}
    file_attrs = data.info.get("mode", {}).get("hdf5_attrs", {})
    return write_demos(out, episodes(), attrs=file_attrs)
