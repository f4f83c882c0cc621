"""Demonstration data: HDF5 datasets, normalisation, mixtures and batch collation."""

from .collate import collate
from .hdf5 import DatasetError, DemoDataset, write_demos
from .normalize import NormStats

__all__ = ["DatasetError", "DemoDataset", "NormStats", "collate", "write_demos"]
