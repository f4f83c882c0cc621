"""EDM diffusion and samplers."""

from .edm import EDM
from .rtc import RTC_SCHEDULES, Inpaint, make_inpaint, prefix_weights
from .sampling import SCHEDULES, ddim, ddim_steps, get_sigmas, medoid, sample

__all__ = ["EDM", "Inpaint", "RTC_SCHEDULES", "SCHEDULES", "ddim", "ddim_steps", "get_sigmas",
           "make_inpaint", "medoid", "prefix_weights", "sample"]
