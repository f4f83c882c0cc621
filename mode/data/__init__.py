"""Demonstration data: HDF5 files and LeRobotDataset v3 folders, normalisation, mixtures and
batch collation."""

from .collate import collate
from .hdf5 import DatasetError, DemoDataset, write_demos
from .lerobot_v3 import LeRobotV3Dataset
from .normalize import NormStats
from .sources import open_dataset

__all__ = ["DatasetError", "DemoDataset", "LeRobotV3Dataset", "NormStats", "collate",
           "open_dataset", "write_demos"]
