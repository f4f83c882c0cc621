"""mode: Mixture-of-Denoising-Experts (MoDE) diffusion policies.

Public API: MoDEConfig, MoDE, EDM, sample, count_parameters, compile_cached, RouteTable,
build_info.
"""

import torch  # noqa: F401  (loads torch's libgomp first, so the extension shares it)

from .config import MoDEConfig
from .diffusion import EDM, get_sigmas, sample
from .kernels import build_info
from .nn import MoDE, count_parameters
from .route_table import NotCacheableError, RouteTable
from .cache import CachedMoDE, compile_cached

__version__ = "0.1.0"

__all__ = ["CachedMoDE", "EDM", "MoDE", "MoDEConfig", "NotCacheableError", "RouteTable",
           "__version__", "build_info", "compile_cached", "count_parameters", "get_sigmas",
           "sample"]
