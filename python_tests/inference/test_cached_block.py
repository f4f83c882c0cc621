"""The native CachedBlock and DenoiserStep against the model's own PyTorch block and denoiser, in
every weight format: with the weights rounded as the format stores them, the native results equal
the eval-mode PyTorch ones to fp32 accuracy (so a format differs from fp32 by its rounding only).

One exception is by design: the per-step q/k/v bias folds the noise embedding (or FiLM shift)
through the fp32 weight, e W + b, so only RMSNorm(x) meets the rounded weight. The block reference
applies that exact bias; the sampling reference uses a model without noise in attention."""

import pytest
import torch

import mode
from conftest import random_cond, tiny_config
from mode.diffusion import get_sigmas
from test_compile import trained_like

FORMATS = ["float32", "bfloat16", "int8"]


def int8_rows(w: torch.Tensor) -> torch.Tensor:
    """Symmetric per-row int8 as the packer stores it: q = round(w 127 / max|row|), w' = q s."""
    amax = w.abs().amax(dim=-1, keepdim=True)
    q = torch.where(amax > 0, torch.round(w * 127 / amax), torch.zeros_like(w)).clamp(-127, 127)
    return q * (amax / 127)


@torch.no_grad()
def rounded(model: mode.MoDE, fmt: str) -> mode.MoDE:
    """The model with the packed matrices (q/k/v, output, experts) rounded to `fmt`; gains,
    biases, embeddings and the head stay fp32, as in the native step."""
    if fmt == "float32":
        return model
    r = (lambda w: w.bfloat16().float()) if fmt == "bfloat16" else int8_rows
    for block in model.blocks:
        block.qkv_fp32 = block.attn.qkv.weight.clone()
        block.attn.qkv.weight.copy_(r(block.attn.qkv.weight))
        block.attn.proj.weight.copy_(r(block.attn.proj.weight))
        for bank in (block.moe.experts, block.moe.shared):
            if bank is not None:
                bank.w_in.copy_(r(bank.w_in))           # [E, 2H, D]: rows over D
                bank.w_out.copy_(r(bank.w_out))         # [E, D, H]: rows over H
    return model


@torch.no_grad()
def folded_bias_block(block, h, e, cfg):
    """block(h, e) with the q/k/v bias of the native fold: the shift that enters attention (the
    noise embedding, or FiLM's b1) goes through the fp32 weight."""
    if not hasattr(block, "qkv_fp32"):
        return block(h, e)[0]
    shift = block.film(e).chunk(4, dim=-1)[1] if block.film is not None else \
        e if cfg.noise_in_attention else torch.zeros_like(e)
    bias = block.attn.qkv.bias.clone()
    block.attn.qkv.bias += shift[0] @ (block.qkv_fp32 - block.attn.qkv.weight).T
    try:
        return block(h, e)[0]
    finally:
        block.attn.qkv.bias.copy_(bias)


@pytest.mark.parametrize("fmt", FORMATS)
@pytest.mark.parametrize("overrides", [dict(), dict(shared_expert=True),
                                       dict(noise_conditioning="film"),
                                       dict(block_style="authors")],
                         ids=["mode", "shared", "film", "authors"])
def test_cached_block_equals_the_pytorch_block(fmt, overrides):
    cfg = tiny_config(n_layers=2, **overrides)
    model = trained_like(mode.MoDE(cfg))
    fast = mode.compile_cached(model, steps=5, weights=fmt)
    model = rounded(model, fmt)
    sigmas = get_sigmas("exponential", 5)
    h0 = torch.randn(3, cfg.n_tokens, cfg.embed_dim)
    for step in range(5):
        c_noise = sigmas[step].float().log().expand(3) / 4
        e = model.noise_emb(c_noise)
        for block, native in zip(model.blocks, fast.layers):
            with torch.no_grad():
                ref = folded_bias_block(block, h0, e, cfg)
            got = h0.clone()
            native(got, step)
            assert (got - ref).abs().max() <= 1e-4 * (1 + ref.abs().max()), (fmt, step)


@pytest.mark.parametrize("fmt", FORMATS)
def test_denoiser_step_equals_the_rounded_model_over_a_sampling(fmt):
    cfg = tiny_config(n_layers=3, noise_conditioning="token")
    model = trained_like(mode.MoDE(cfg))
    cond = random_cond(cfg, 2)
    noise = torch.randn(2, cfg.action_horizon, cfg.action_dim)
    fast = mode.compile_cached(model, weights=fmt)
    got = fast.sample(cond, noise)
    ref = mode.sample(rounded(model, fmt), cond, noise)
    assert (got - ref).abs().max() <= 1e-4 * (1 + ref.abs().max())
