"""mode: Mixture-of-Denoising-Experts (MoDE) diffusion policies.

Public API: MoDEConfig, MoDE, EDM, sample, count_parameters (the denoiser); compile_cached,
CachedMoDE, RouteTable (expert caching); AsyncPolicy (chunks computed ahead on a background
thread); export_onnx, onnx_sample (the cached model in ONNX, sampled with onnxruntime);
MoDEPolicy, PolicyConfig, CachedPolicy, DemoDataset,
NormStats, write_demos (policies and data); build_info.
"""

import torch  # noqa: F401  (loads torch's libgomp first, so the extension shares it)

from .data import DemoDataset, NormStats, write_demos
from .diffusion import EDM, get_sigmas, sample
from .inference import (AsyncPolicy, CachedMoDE, CachedPolicy, NotCacheableError, RouteTable,
                        compile_cached)
from .inference.native import build_info
from .nn import MoDE, MoDEConfig, count_parameters
from .inference.onnx_loop import onnx_sample
from .policy import MoDEPolicy, PolicyConfig
from .policy.onnx_export import export_onnx

__version__ = "0.1.0"

__all__ = ["AsyncPolicy", "CachedMoDE", "CachedPolicy", "DemoDataset", "MoDEPolicy", "NormStats",
           "PolicyConfig",
           "write_demos", "EDM", "MoDE", "MoDEConfig", "NotCacheableError", "RouteTable",
           "__version__", "build_info", "compile_cached", "count_parameters", "export_onnx",
           "get_sigmas", "onnx_sample", "sample"]
