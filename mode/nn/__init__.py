"""Neural network modules of the MoDE denoiser."""

from .attention import CausalSelfAttention
from .embeddings import NoiseEmbedding
from .experts import SwiGLUExperts, swiglu_reference
from .moe import MoELayer
from .norm import RMSNorm
from .router import Router, Routing, load_balancing_loss, select_experts
from .transformer import Block, DenoiserOutput, MoDE, count_parameters

__all__ = ["Block", "CausalSelfAttention", "DenoiserOutput", "MoDE", "MoELayer", "NoiseEmbedding",
           "RMSNorm", "Router", "Routing", "SwiGLUExperts", "count_parameters",
           "load_balancing_loss", "select_experts", "swiglu_reference"]
