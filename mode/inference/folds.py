"""The cached MoDE denoiser D(x; sigma_i) for step i of a fixed schedule, with every fold applied.

Exact folds, all plain algebra (see compile.py for when they are rebuilt):
- the noise embedding e_i is constant per step, so the noise token is a per-step constant and the
  noise term of attention, (RMSNorm(x) + e_i) W + b, becomes RMSNorm(x) W + (e_i W + b): a
  per-(step, layer) q/k/v bias;
- FiLM (when configured) becomes a per-(step, layer) gain folded into the RMSNorm weight and a
  shift folded into that bias (attention) or kept as a per-step shift (MLP);
- the router is gone: each (step, layer) runs its table row's experts, fused.

Two implementations: TorchCachedDenoiser (plain PyTorch on views of the model's weights, an
nn.Module that torch.compile can freeze) and NativeCachedDenoiser (one native.DenoiserStep call per
denoising step, embedding and head included, on weights packed once; under torch.compile it
composes the blocks' custom ops with the PyTorch embedding and output code of the base class).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ..diffusion import EDM
from ..nn import MoDE
from ..nn.norm import rms_normalize as rms
from . import native
from .route_table import RouteTable


@dataclass
class LayerFolds:
    attn_gain: Tensor         # [S, D] RMSNorm gain of the attention input (FiLM folded in)
    qkv_bias: Tensor          # [S, 3D] q/k/v bias with the noise embedding (or FiLM shift) folded in
    mlp_gain: Tensor          # [S, D]
    mlp_shift: Tensor | None  # [S, D] FiLM shift of the MLP input, None without FiLM


@torch.no_grad()
def fold_layers(model: MoDE, e: Tensor) -> list[LayerFolds]:
    """Per-(step, layer) constants from the noise embeddings e [S, D] of the schedule's steps."""
    cfg = model.cfg
    folds = []
    for block in model.blocks:
        S, D = e.shape
        attn_gain = block.attn_norm.weight.expand(S, D)
        mlp_gain = block.mlp_norm.weight.expand(S, D)
        attn_shift = e if cfg.noise_in_attention else torch.zeros_like(e)
        mlp_shift = None
        if block.film is not None:
            g1, b1, g2, b2 = block.film(e).chunk(4, dim=-1)
            attn_gain, mlp_gain = attn_gain * (1 + g1), mlp_gain * (1 + g2)
            attn_shift, mlp_shift = b1, b2
        qkv_bias = attn_shift @ block.attn.qkv.weight.T + block.attn.qkv.bias
        folds.append(LayerFolds(attn_gain.contiguous(), qkv_bias, mlp_gain.contiguous(), mlp_shift))
    return folds


class CachedDenoiser(nn.Module):
    """Token embedding and output head of the cached model; subclasses run the blocks.

    forward(x, cond_tokens, step) = D(x; sigma_step) for noisy actions x [B, chunk, A];
    cond_tokens [B, n_cond, D] from cond_tokens(cond) (constant over one sampling).
    """

    def __init__(self, model: MoDE, table: RouteTable, act_dtype: torch.dtype):
        super().__init__()
        self.cfg = model.cfg
        self.act_dtype = act_dtype
        S = table.steps
        sigma = table.sigmas[:S].to(next(model.parameters()).dtype)
        edm = EDM.for_model(model)
        c_skip, c_out, c_in, c_noise = edm.scalings(sigma)
        # Python floats: the per-step scalings are constants of the compiled program.
        self.scalings = [(float(c_skip[i]), float(c_out[i]), float(c_in[i])) for i in range(S)]
        # The input scale of a flagged clean prefix (MoDEConfig.rtc_prefix_input), None: c_in.
        clean = getattr(model.cfg, "rtc_prefix_input", "c_in") == "clean"
        self.prefix_scale = 1.0 / edm.sigma_data if clean else None
        with torch.no_grad():
            e = model.noise_emb(c_noise)                               # [S, D]
        self.folds = fold_layers(model, e)
        cast = lambda t: t.detach().to(act_dtype)  # noqa: E731  (a view for float32)
        self.register_buffer("noise_token", cast(e), persistent=False)
        self.register_buffer("goal_w", cast(model.goal_proj.weight), persistent=False)
        self.register_buffer("obs_w", None if model.obs_proj is None else
                             cast(model.obs_proj.weight), persistent=False)
        self.register_buffer("action_w", cast(model.action_proj.weight), persistent=False)
        self.register_buffer("pos", cast(model.pos_emb[0]), persistent=False)
        self.register_buffer("prefix_emb", None if model.prefix_emb is None else
                             cast(model.prefix_emb), persistent=False)
        self.register_buffer("norm_gain", cast(model.norm.weight), persistent=False)
        self.register_buffer("head_w", cast(model.head.weight), persistent=False)
        self.register_buffer("head_b", cast(model.head.bias), persistent=False)

    def cond_tokens(self, cond: dict[str, Tensor]) -> Tensor:
        """Once per sampling, on torch's threads."""
        parts = [(cond["goal"].to(self.act_dtype) @ self.goal_w.T).unsqueeze(1)]
        if self.obs_w is not None:
            parts.append(cond["obs"].to(self.act_dtype) @ self.obs_w.T)
        tokens = torch.cat(parts, dim=1)
        return tokens + self.pos[: tokens.shape[1]]

    def action_pos(self, prefix: int = 0) -> Tensor:
        """[chunk, D]: the action tokens' positions, plus the prefix flag embedding on the
        first `prefix` of them (real-time chunking trained with prefixes)."""
        pos = self.pos[-self.cfg.action_horizon:]
        if not prefix:
            return pos
        if self.prefix_emb is None:
            raise ValueError("a flagged prefix: this model was not trained with real-time "
                             "chunking prefixes (MoDEConfig.rtc_prefix_steps = 0)")
        flag = torch.zeros_like(pos)
        flag[:prefix] = self.prefix_emb
        return pos + flag

    def linear(self, x: Tensor, name: str, threads: int | None) -> Tensor:
        """x @ W^T for the action embedding ("action"), + bias for the head ("head")."""
        return F.linear(x, getattr(self, f"{name}_w"), self.head_b if name == "head" else None)

    def blocks(self, h: Tensor, step: int, threads: int | None) -> Tensor:
        raise NotImplementedError

    def forward(self, x: Tensor, cond_tokens: Tensor, step: int,
                threads: int | None = None, prefix: int = 0) -> Tensor:
        """threads: of the native kernels (default torch.get_num_threads()); the torch blocks
        run on torch's own threads. prefix: the first `prefix` actions are a flagged clean
        prefix (the trained form of real-time chunking, mode.diffusion.rtc)."""
        cfg = self.cfg
        c_skip, c_out, c_in = self.scalings[step]
        xin = c_in * x
        if prefix and self.prefix_scale is not None:
            xin[:, :prefix] = self.prefix_scale * x[:, :prefix]
        act = self.linear(xin.to(self.act_dtype), "action", threads)
        parts = [cond_tokens, act + self.action_pos(prefix)]
        if cfg.has_noise_token:
            parts.insert(0, self.noise_token[step].expand(x.shape[0], 1, -1))
        h = self.blocks(torch.cat(parts, dim=1).contiguous(), step, threads)
        h = rms(h[:, -cfg.action_horizon:], cfg.norm_eps) * self.norm_gain
        out = self.linear(h, "head", threads)
        return c_skip * x + c_out * out.to(x.dtype)


class TorchCachedDenoiser(CachedDenoiser):
    """Blocks in PyTorch eager, experts looped over the step's table row on weight views."""

    def __init__(self, model: MoDE, table: RouteTable, dtype: torch.dtype):
        super().__init__(model, table, dtype)
        cast = lambda t: t.detach().to(dtype)  # noqa: E731
        # Python (expert, weight) lists: constant per step for eager code and for torch.compile.
        self.routes = [[list(zip(table.ids[i, l].tolist(), table.weights[i, l].tolist()))
                        for l in range(self.cfg.n_layers)] for i in range(table.steps)]
        self.has_shared = [block.moe.shared is not None for block in model.blocks]
        for l, (block, f) in enumerate(zip(model.blocks, self.folds)):
            moe = block.moe
            tensors = dict(attn_gain=f.attn_gain, qkv_bias=f.qkv_bias, mlp_gain=f.mlp_gain,
                           mlp_shift=f.mlp_shift, qkv_w=block.attn.qkv.weight,
                           proj_w=block.attn.proj.weight, q_gain=block.attn.q_norm.weight,
                           k_gain=block.attn.k_norm.weight, w_in=moe.experts.w_in,
                           b_in=moe.experts.b_in, w_out=moe.experts.w_out)
            if moe.shared is not None:
                tensors.update(s_in=moe.shared.w_in, s_b=moe.shared.b_in, s_out=moe.shared.w_out)
            for name, t in tensors.items():
                self.register_buffer(f"l{l}_{name}", None if t is None else cast(t),
                                     persistent=False)

    def _expert(self, l: int, prefix: tuple[str, str, str], e: int, m: Tensor) -> Tensor:
        w_in, b_in, w_out = (getattr(self, f"l{l}_{n}") for n in prefix)
        value, gate = F.linear(m, w_in[e], b_in[e]).chunk(2, dim=-1)
        return F.linear(value * F.silu(gate), w_out[e])

    def blocks(self, h: Tensor, step: int, threads: int | None = None) -> Tensor:
        cfg = self.cfg
        B, T, D = h.shape
        eps = cfg.norm_eps
        for l in range(cfg.n_layers):
            g = lambda n: getattr(self, f"l{l}_{n}")  # noqa: E731
            a = (rms(h, eps) * g("attn_gain")[step]).view(B * T, D)
            qkv = torch.addmm(g("qkv_bias")[step], a, g("qkv_w").T)
            q, k, v = qkv.view(B, T, 3, cfg.n_heads, cfg.head_dim).unbind(dim=2)
            q = (rms(q, eps) * g("q_gain")).transpose(1, 2)
            k = (rms(k, eps) * g("k_gain")).transpose(1, 2)
            y = F.scaled_dot_product_attention(q, k, v.transpose(1, 2), is_causal=True)
            h = h + (y.transpose(1, 2).reshape(B * T, D) @ g("proj_w").T).view(B, T, D)
            m = rms(h, eps) * g("mlp_gain")[step]
            if g("mlp_shift") is not None:
                m = m + g("mlp_shift")[step]
            out = self.mixture(l, step, m.view(B * T, D))
            if self.has_shared[l]:
                out = out + self._expert(l, ("s_in", "s_b", "s_out"), 0, m.view(B * T, D))
            h = (h if cfg.block_style == "prenorm" else m) + out.view(B, T, D)
        return h

    def mixture(self, l: int, step: int, flat: Tensor) -> Tensor:
        """The routed experts of (step, layer l) on flat [N, D], weighted: one after another."""
        out = None
        for e, w in self.routes[step][l]:
            y = self._expert(l, ("w_in", "b_in", "w_out"), e, flat) * w
            out = y if out is None else out + y
        return out


class NativeCachedDenoiser(CachedDenoiser):
    """A whole step is one native call (native.DenoiserStep) over blocks packed once in the
    weight format `weights` ("float32", "bfloat16" or "int8" storage) at compute precision
    `compute` (see native.py); the embedding, head and attention stay fp32. Under torch.compile
    the step is composed in Python around the blocks' custom ops instead (the same computation)."""

    def __init__(self, model: MoDE, table: RouteTable, weights: str, compute: str = "float32"):
        super().__init__(model, table, torch.float32)
        bank = lambda b: (b.w_in, b.b_in, b.w_out)  # noqa: E731
        self.native = []
        for l, (block, f) in enumerate(zip(model.blocks, self.folds)):
            moe = block.moe
            self.native.append(native.CachedBlock(
                qkv_w=block.attn.qkv.weight, proj_w=block.attn.proj.weight,
                experts=bank(moe.experts), shared=None if moe.shared is None else bank(moe.shared),
                q_gain=block.attn.q_norm.weight, k_gain=block.attn.k_norm.weight,
                attn_gain=f.attn_gain, qkv_bias=f.qkv_bias, mlp_gain=f.mlp_gain,
                mlp_shift=f.mlp_shift, route_ids=table.ids[:, l],
                route_weights=table.weights[:, l],
                n_heads=self.cfg.n_heads, eps=self.cfg.norm_eps,
                prenorm=self.cfg.block_style == "prenorm", weights=weights, compute=compute))
        self.folds = []                     # baked into the native blocks; drop the copies
        self.step_kernel = self.make_step(0)
        self.nbytes = self.step_kernel.nbytes
        # One step per flagged prefix length (trained real-time chunking), built on first use:
        # they share the packed blocks and differ only in the action tokens' positions.
        self.prefix_steps: dict[int, native.DenoiserStep] = {0: self.step_kernel}

    def make_step(self, prefix: int) -> native.DenoiserStep:
        cfg = self.cfg
        scalings = torch.tensor(self.scalings, dtype=torch.float32)      # [S, (skip, out, in)]
        return native.DenoiserStep(
            blocks=self.native, action_w=self.action_w, head_w=self.head_w, head_b=self.head_b,
            noise_token=self.noise_token if cfg.has_noise_token else None,
            action_pos=self.action_pos(prefix).contiguous(), norm_gain=self.norm_gain,
            c_skip=scalings[:, 0], c_out=scalings[:, 1], c_in=scalings[:, 2],
            n_cond=self.pos.shape[0] - cfg.action_horizon, eps=cfg.norm_eps)

    def forward(self, x: Tensor, cond_tokens: Tensor, step: int,
                threads: int | None = None, prefix: int = 0) -> Tensor:
        if torch.compiler.is_compiling():
            return super().forward(x, cond_tokens, step, threads, prefix)
        if prefix not in self.prefix_steps:
            self.prefix_steps[prefix] = self.make_step(prefix)
        if prefix and self.prefix_scale is not None:
            # The native step scales every action by c_in: the clean prefix goes in pre-scaled
            # to reach the network at prefix_scale. Its rows of D are then not D(x) (the
            # skip term sees the pre-scaled rows), which is harmless: the trained form pins
            # the prefix after every step (Inpaint.apply), so those rows are never read.
            x = x.clone()
            x[:, :prefix] *= self.prefix_scale / self.scalings[step][2]
        return self.prefix_steps[prefix](x, cond_tokens, step, threads)

    def blocks(self, h: Tensor, step: int, threads: int | None) -> Tensor:
        for block in self.native:
            block(h, step, threads)         # in place
        return h
