"""Neural network modules of the denoisers: MoDE, its parts, the baselines and their contract."""

from .attention import CausalSelfAttention
from .config import MoDEConfig
from .denoiser import DenoiserOutput, TokenLayout, check_denoiser_inputs
from .embeddings import NoiseEmbedding
from .experts import SwiGLUExperts, swiglu_reference
from .moe import MoELayer
from .norm import RMSNorm
from .router import Router, Routing, load_balancing_loss, select_experts
from .transformer import Block, MoDE, count_parameters

__all__ = ["Block", "CausalSelfAttention", "DenoiserOutput", "MoDE", "MoDEConfig", "MoELayer",
           "NoiseEmbedding", "RMSNorm", "Router", "Routing", "SwiGLUExperts", "TokenLayout",
           "check_denoiser_inputs", "count_parameters", "load_balancing_loss", "select_experts",
           "swiglu_reference"]
