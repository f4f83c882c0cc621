"""EDM diffusion and samplers."""

from .edm import EDM
from .sampling import SCHEDULES, ddim, ddim_steps, get_sigmas, sample

__all__ = ["EDM", "SCHEDULES", "ddim", "ddim_steps", "get_sigmas", "sample"]
