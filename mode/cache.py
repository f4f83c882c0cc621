"""compile_cached: MoDE inference with the router removed and per-step constants folded.

For a fixed sampling schedule the route table gives every (step, layer) its experts and weights.
Exact folds, all plain algebra:
- the noise embedding e_i is constant per step, so the noise token is a per-step constant and the
  noise term of attention, (RMSNorm(x) + e_i) W + b, becomes RMSNorm(x) W + (e_i W + b): a
  per-(step, layer) q/k/v bias;
- FiLM (when configured) is a per-(step, layer) gain folded into the RMSNorm weight, plus a shift
  folded into that bias;
- the chosen experts run as one fused call reading the stacked expert weights in place.
The compiled object follows the model's weights: when any parameter changes (an optimizer step,
load_state_dict, an EMA swap) the table and folds are rebuilt before the next sampling.
"""

from __future__ import annotations

from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor

from . import kernels
from .diffusion import EDM, get_sigmas
from .diffusion.sampling import check_noise
from .nn import MoDE
from .route_table import RouteTable, check_cacheable

BACKENDS = ("native", "torch")
DTYPES = {"float32": torch.float32, "bfloat16": torch.bfloat16}


class CachedMoDE:
    """A MoDE model compiled for one sampling schedule; `.sample(cond, noise)` equals
    `mode.sample(model.eval(), cond, noise, ...)` with the same schedule.

    backend "native": each block is one mode._C call on weights packed once (fp32 or bf16
    storage, fp32 activations and accumulation) with the folds baked in; "torch": the same folded
    computation in PyTorch eager on weight views (the paper's cached fused MLP in PyTorch), in
    the chosen dtype.
    """

    def __init__(self, model: MoDE, steps: int = 10, schedule: str = "exponential",
                 sigma_min: float = 1e-3, sigma_max: float = 80.0, dtype: str = "float32",
                 backend: str = "native"):
        check_cacheable(model)
        if dtype not in DTYPES:
            raise ValueError(f"dtype={dtype!r}: must be one of {sorted(DTYPES)}")
        if backend not in BACKENDS:
            raise ValueError(f"backend={backend!r}: must be one of {BACKENDS}")
        if next(model.parameters()).device.type != "cpu":
            raise ValueError("compile_cached targets the CPU; move the model with .cpu() first")
        self.model = model
        self.cfg = model.cfg
        self.dtype = DTYPES[dtype]
        self.backend = backend
        # Native kernels keep activations fp32 whatever the weight dtype.
        self.act_dtype = torch.float32 if backend == "native" else self.dtype
        self.schedule = (schedule, steps, sigma_min, sigma_max)
        self.sigmas = get_sigmas(schedule, steps, sigma_min, sigma_max)
        self.rebuilds = 0
        self._fingerprint: tuple | None = None
        self._build()

    # ---- building ----------------------------------------------------------------------
    def _weights_fingerprint(self) -> tuple:
        # _version bumps on every in-place write (optimizer step, load_state_dict's copy_);
        # data_ptr changes when a parameter's storage is swapped (EMA swap, .data = ...).
        return tuple((p.data_ptr(), p._version) for p in self.model.parameters())

    @torch.no_grad()
    def _build(self) -> None:
        model, cfg = self.model, self.cfg
        self.table = RouteTable.build(model, self.sigmas)
        S, L, D = self.table.steps, cfg.n_layers, cfg.embed_dim
        mdtype = next(model.parameters()).dtype
        self.nbytes = 0                         # bytes held by the native blocks (packed weights)
        self._shared_ids = torch.zeros(1, dtype=torch.int64)
        self._shared_w = torch.ones(1, dtype=torch.float32)
        sigma = self.sigmas[:S].to(mdtype)
        c_skip, c_out, c_in, c_noise = EDM.for_model(model).scalings(sigma)
        self.scalings = [(c_skip[i], c_out[i], c_in[i]) for i in range(S)]
        e = model.noise_emb(c_noise)                                # [S, D]
        cast = lambda t: t.detach().to(self.act_dtype)  # noqa: E731  (no copy for float32)
        self.noise_token = cast(e)
        self.layers = []
        for index, block in enumerate(model.blocks):
            attn_gain = block.attn_norm.weight.expand(S, D)
            mlp_gain = block.mlp_norm.weight.expand(S, D)
            attn_shift = e if cfg.noise_in_attention else torch.zeros_like(e)
            mlp_shift = None
            if block.film is not None:
                g1, b1, g2, b2 = block.film(e).chunk(4, dim=-1)     # [S, D] each
                attn_gain, mlp_gain = attn_gain * (1 + g1), mlp_gain * (1 + g2)
                attn_shift, mlp_shift = b1, b2
            qkv_bias = attn_shift @ block.attn.qkv.weight.T + block.attn.qkv.bias  # [S, 3D]
            if self.backend == "native":
                self.layers.append(self._native_block(block, attn_gain, qkv_bias, mlp_gain,
                                                      mlp_shift, self.table.ids[:, index],
                                                      self.table.weights[:, index]))
                continue
            layer = dict(
                attn_gain=cast(attn_gain.contiguous()), qkv_bias=cast(qkv_bias),
                q_gain=cast(block.attn.q_norm.weight), k_gain=cast(block.attn.k_norm.weight),
                mlp_gain=cast(mlp_gain.contiguous()),
                mlp_shift=None if mlp_shift is None else cast(mlp_shift))
            layer.update(self._torch_ops(block))
            self.layers.append(layer)
        self.goal_w = cast(model.goal_proj.weight)
        self.obs_w = None if model.obs_proj is None else cast(model.obs_proj.weight)
        self.action_w = cast(model.action_proj.weight)
        self.pos = cast(model.pos_emb[0])
        self.norm_gain = cast(model.norm.weight)
        self.head_w, self.head_b = cast(model.head.weight), cast(model.head.bias)
        self._fingerprint = self._weights_fingerprint()

    def refresh(self) -> bool:
        """Rebuild the table and folds if the model's weights changed; True when rebuilt."""
        if self._weights_fingerprint() == self._fingerprint:
            return False
        self._build()
        self.rebuilds += 1
        return True

    # ---- inference ---------------------------------------------------------------------
    def _rms(self, x: Tensor) -> Tensor:
        eps = self.cfg.norm_eps
        return x * x.pow(2).mean(dim=-1, keepdim=True).clamp_min(eps * eps).rsqrt()

    def _native_block(self, block: Any, attn_gain: Tensor, qkv_bias: Tensor, mlp_gain: Tensor,
                      mlp_shift: Tensor | None, ids: Tensor, weights: Tensor) -> Any:
        moe = block.moe
        bank = lambda b: (b.w_in, b.b_in, b.w_out)  # noqa: E731
        native = kernels.CachedBlock(
            qkv_w=block.attn.qkv.weight, proj_w=block.attn.proj.weight, experts=bank(moe.experts),
            shared=None if moe.shared is None else bank(moe.shared),
            q_gain=block.attn.q_norm.weight, k_gain=block.attn.k_norm.weight,
            attn_gain=attn_gain, qkv_bias=qkv_bias, mlp_gain=mlp_gain, mlp_shift=mlp_shift,
            ids=ids, weights=weights, n_heads=self.cfg.n_heads, eps=self.cfg.norm_eps,
            prenorm=self.cfg.block_style == "prenorm",
            dtype="float32" if self.dtype == torch.float32 else "bfloat16")
        self.nbytes += native.nbytes
        return native

    def _torch_ops(self, block: Any) -> dict[str, Any]:
        """The block's matmuls in PyTorch eager on views of the weights (no per-step copies)."""
        moe = block.moe
        banks = [moe.experts] + ([moe.shared] if moe.shared is not None else [])
        qkv_w = block.attn.qkv.weight.detach().to(self.dtype)
        proj_w = block.attn.proj.weight.detach().to(self.dtype)
        weights = [[t.detach().to(self.dtype) for t in (b.w_in, b.b_in, b.w_out)] for b in banks]

        def experts_op(bank: list[Tensor]):
            w_in, b_in, w_out = bank
            H = w_out.shape[-1]

            def run(m: Tensor, ids: Tensor, router_w: Tensor) -> Tensor:
                out = None
                for e, w in zip(ids.tolist(), router_w.tolist()):
                    value, gate = F.linear(m, w_in[e], b_in[e]).split(H, dim=-1)
                    y = F.linear(value * F.silu(gate), w_out[e]) * w
                    out = y if out is None else out + y
                return out
            return run

        return dict(qkv=lambda a, bias: torch.addmm(bias, a, qkv_w.T),
                    proj=lambda y: y @ proj_w.T, experts=experts_op(weights[0]),
                    shared=experts_op(weights[1]) if len(weights) > 1 else None)

    def _block(self, i: int, layer: int, h: Tensor) -> Tensor:
        if self.backend == "native":
            self.layers[layer](h, i)                                # in place
            return h
        cfg, p = self.cfg, self.layers[layer]
        B, T, D = h.shape
        nh, hd = cfg.n_heads, cfg.head_dim
        a = (self._rms(h) * p["attn_gain"][i]).view(B * T, D)
        qkv = p["qkv"](a, p["qkv_bias"][i]).view(B, T, 3, nh, hd)
        q, k, v = qkv.unbind(dim=2)
        q = (self._rms(q) * p["q_gain"]).transpose(1, 2)
        k = (self._rms(k) * p["k_gain"]).transpose(1, 2)
        y = F.scaled_dot_product_attention(q, k, v.transpose(1, 2), is_causal=True)
        h = h + p["proj"](y.transpose(1, 2).reshape(B * T, D)).view(B, T, D)
        m = self._rms(h) * p["mlp_gain"][i]
        if p["mlp_shift"] is not None:
            m = m + p["mlp_shift"][i]
        flat = m.reshape(B * T, D)
        ids, weights = self.table.lookup(i, layer)
        y = p["experts"](flat, ids, weights)
        if p["shared"] is not None:
            y = y + p["shared"](flat, self._shared_ids, self._shared_w)
        base = h if cfg.block_style == "prenorm" else m
        return base + y.view(B, T, D)

    def _cond_tokens(self, cond: dict[str, Tensor]) -> Tensor:
        """Goal and observation tokens with positions: the same at every step of one sampling."""
        parts = [(cond["goal"].to(self.act_dtype) @ self.goal_w.T).unsqueeze(1)]
        if self.obs_w is not None:
            parts.append(cond["obs"].to(self.act_dtype) @ self.obs_w.T)
        tokens = torch.cat(parts, dim=1)
        return tokens + self.pos[: tokens.shape[1]]

    def denoise(self, step: int, x: Tensor, cond_tokens: Tensor) -> Tensor:
        """D(x; sigma_step) for noisy actions x [B, chunk, A] (model dtype)."""
        cfg = self.cfg
        c_skip, c_out, c_in = self.scalings[step]
        B = x.shape[0]
        act = (c_in * x).to(self.act_dtype) @ self.action_w.T + self.pos[cond_tokens.shape[1]:]
        parts = [cond_tokens, act]
        if cfg.has_noise_token:
            parts.insert(0, self.noise_token[step].expand(B, 1, -1))
        h = torch.cat(parts, dim=1).contiguous()
        for layer in range(cfg.n_layers):
            h = self._block(step, layer, h)
        h = self._rms(h[:, -cfg.action_horizon:]) * self.norm_gain
        out = F.linear(h, self.head_w, self.head_b)
        return c_skip * x + c_out * out.to(x.dtype)

    def sample(self, cond: dict[str, Tensor], noise: Tensor) -> Tensor:
        """noise: standard normal [B, chunk, action_dim] -> actions [B, chunk, action_dim]."""
        check_noise(self.cfg, noise)
        self.model.check_inputs(noise, torch.zeros(noise.shape[0]), cond)
        self.refresh()
        with torch.inference_mode():
            cond_tokens = self._cond_tokens(cond)
            x = noise * self.sigmas[0].item()
            for i in range(self.table.steps):
                d = self.denoise(i, x, cond_tokens)
                s, s_next = float(self.sigmas[i]), float(self.sigmas[i + 1])
                x = d if s_next == 0.0 else (s_next / s) * x + (1 - s_next / s) * d
        return x

    def __repr__(self) -> str:
        name, steps, lo, hi = self.schedule
        return (f"CachedMoDE(schedule={name!r}, steps={steps}, sigma=[{lo}, {hi}], "
                f"dtype={str(self.dtype).replace('torch.', '')}, backend={self.backend!r})")


def compile_cached(model: Any, steps: int = 10, schedule: str = "exponential",
                   sigma_min: float = 1e-3, sigma_max: float = 80.0, dtype: str = "float32",
                   backend: str = "native") -> CachedMoDE:
    """Precompute the experts of every denoising step and return a fast inference object.

    Raises NotCacheableError (a ValueError) for token routing instead of silently falling back.
    """
    return CachedMoDE(model, steps=steps, schedule=schedule, sigma_min=sigma_min,
                      sigma_max=sigma_max, dtype=dtype, backend=backend)
