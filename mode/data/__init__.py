"""Demonstration data: HDF5 reading/writing and normalisation statistics."""

from .hdf5 import DatasetError, DemoDataset, write_demos
from .normalize import NormStats

__all__ = ["DatasetError", "DemoDataset", "NormStats", "write_demos"]
