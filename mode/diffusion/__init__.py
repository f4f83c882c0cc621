"""EDM diffusion and samplers."""

from .edm import EDM
from .sampling import SCHEDULES, ddim, get_sigmas, sample

__all__ = ["EDM", "SCHEDULES", "ddim", "get_sigmas", "sample"]
