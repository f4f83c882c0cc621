"""open_dataset: demonstrations by what the path is (an HDF5 file or a LeRobotDataset v3 folder)."""

from __future__ import annotations

from pathlib import Path

from .hdf5 import DatasetError, DemoDataset
from .lerobot_v3 import LeRobotV3Dataset, is_v3_dataset


def open_dataset(path: str | Path, obs_keys: list[str], chunk: int = 10,
                 goal_key: str | None = None) -> "DemoDataset | LeRobotV3Dataset":
    """The windowed dataset of `path`: a folder with meta/info.json is read as LeRobot v3, a
    file as HDF5. Anything else is a DatasetError saying which of the two was expected."""
    p = Path(path)
    if p.is_dir():
        # A folder with meta/ is a v3 dataset, complete or not: the reader names what is missing.
        if not is_v3_dataset(p) and not (p / "meta").is_dir():
            raise DatasetError(f"{path}: a folder without meta/info.json (not a LeRobotDataset v3 "
                               "folder; mode reads those and HDF5 files)")
        return LeRobotV3Dataset(p, obs_keys, chunk=chunk, goal_key=goal_key)
    if p.is_file():
        return DemoDataset(p, obs_keys, chunk=chunk, goal_key=goal_key)
    # A missing path: the v3 reader's message covers hub repo ids too.
    return LeRobotV3Dataset(p, obs_keys, chunk=chunk, goal_key=goal_key)
