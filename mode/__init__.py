"""mode: Mixture-of-Denoising-Experts (MoDE) diffusion policies.

Public API: MoDEConfig, MoDE, EDM, sample, count_parameters (the denoiser); compile_cached,
RouteTable (expert caching); MoDEPolicy, PolicyConfig, DemoDataset, NormStats, write_demos
(policies and data); build_info.
"""

import torch  # noqa: F401  (loads torch's libgomp first, so the extension shares it)

from .config import MoDEConfig
from .diffusion import EDM, get_sigmas, sample
from .kernels import build_info
from .nn import MoDE, count_parameters
from .route_table import NotCacheableError, RouteTable
from .cache import CachedMoDE, compile_cached
from .data import DemoDataset, NormStats, write_demos
from .policy import CachedPolicy, MoDEPolicy, PolicyConfig

__version__ = "0.1.0"

__all__ = ["CachedMoDE", "CachedPolicy", "DemoDataset", "MoDEPolicy", "NormStats", "PolicyConfig",
           "write_demos", "EDM", "MoDE", "MoDEConfig", "NotCacheableError", "RouteTable",
           "__version__", "build_info", "compile_cached", "count_parameters", "get_sigmas",
           "sample"]
