"""The dot-product compute precisions of the native kernels (compute="bfloat16": bf16 activations
into VDPBF16PS / AMX; compute="int8": W8A8 into VNNI / AMX) on every ISA level this CPU runs,
against plain references: int8 bit for bit, bf16 to fp32 summation accuracy."""

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

import mode
from conftest import random_cond, tiny_config
from mode.inference import native
from test_compile import trained_like

ISAS = native.available_isas()


def quantize_rows(t: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """int8 per row as the kernels do it: q = round(x * (127 / max|row|)), scale = max|row| / 127
    (numpy float32 arithmetic, the same operations as the C++)."""
    a = t.numpy().astype(np.float32)
    amax = np.abs(a).max(axis=1, keepdims=True).astype(np.float32)
    inv = np.where(amax > 0, np.float32(127.0) / np.maximum(amax, np.float32(1e-38)),
                   np.float32(0)).astype(np.float32)
    q = np.clip(np.rint(a * inv), -127, 127).astype(np.int32)
    return torch.from_numpy(q), torch.from_numpy((amax / np.float32(127.0)).astype(np.float32))


@settings(max_examples=30, deadline=None)
@given(M=st.integers(1, 40), N=st.integers(1, 50), K=st.integers(1, 300), threads=st.integers(1, 2))
def test_int8_compute_is_bit_exact_on_every_level(M, N, K, threads):
    g = torch.Generator().manual_seed(M * 1000 + N * 10 + K)
    w, x = torch.randn(N, K, generator=g), torch.randn(M, K, generator=g)
    qx, sx = quantize_rows(x)
    qw, sw = quantize_rows(w)
    s = (qx.long() @ qw.long().T).numpy().astype(np.float32)      # exact int32 sums
    expected = torch.from_numpy(s * (sx.numpy() * sw.numpy().T))
    lin = native.PackedLinear(w, "int8", "int8")
    for isa in ISAS:
        native.set_kernel_isa(isa)
        try:
            got = lin(x, threads=threads)
        finally:
            native.set_kernel_isa("auto")
        assert torch.equal(got, expected), isa


@settings(max_examples=30, deadline=None)
@given(M=st.integers(1, 40), N=st.integers(1, 50), K=st.integers(1, 300))
def test_bf16_compute_rounds_activations_and_weights_only(M, N, K):
    g = torch.Generator().manual_seed(M * 1000 + N * 10 + K)
    w, x = torch.randn(N, K, generator=g), torch.randn(M, K, generator=g)
    b = torch.randn(N, generator=g)
    ref = x.bfloat16().double() @ w.bfloat16().double().T + b.double()
    lin = native.PackedLinear(w, "bfloat16", "bfloat16")
    assert lin._impl.layout == "pairs"
    for isa in ISAS:
        native.set_kernel_isa(isa)
        try:
            got = lin(x, b)
        finally:
            native.set_kernel_isa("auto")
        torch.testing.assert_close(got.double(), ref, atol=1e-5 * (1 + K ** 0.5), rtol=1e-5)


@pytest.mark.parametrize("compute", ["bfloat16", "int8"])
def test_experts_agree_across_levels_and_stay_near_fp32(compute):
    E, D, H = 4, 96, 200
    g = torch.Generator().manual_seed(0)
    w_in, b_in = torch.randn(E, 2 * H, D, generator=g) / D ** 0.5, 0.1 * torch.randn(E, 2 * H, generator=g)
    w_out = torch.randn(E, D, H, generator=g) / H ** 0.5
    x, ids, rw = torch.randn(14, D, generator=g), torch.tensor([2, 0]), torch.tensor([0.7, 0.3])
    fp32 = native.PackedExperts(w_in, b_in, w_out)(x, ids, rw)
    packed = native.PackedExperts(w_in, b_in, w_out, compute, compute)
    outs = {}
    for isa in ISAS:
        native.set_kernel_isa(isa)
        try:
            outs[isa] = packed(x, ids, rw)
        finally:
            native.set_kernel_isa("auto")
    for isa, out in outs.items():
        # Levels differ only in summation order and in the SiLU's expf (generic vs vector).
        torch.testing.assert_close(out, outs["generic"], atol=2e-3, rtol=2e-3, msg=isa)
        rel = ((out - fp32).norm() / fp32.norm()).item()
        assert rel < (1e-2 if compute == "bfloat16" else 3e-2), (isa, rel)


def test_compute_precision_needs_its_weight_format():
    model = mode.MoDE(tiny_config()).eval()
    with pytest.raises(ValueError, match="compute='bfloat16' needs weights='bfloat16'"):
        mode.compile_cached(model, weights="float32", compute="bfloat16")
    with pytest.raises(ValueError, match="compute='int8' needs weights='int8'"):
        mode.compile_cached(model, weights="bfloat16", compute="int8")
    with pytest.raises(ValueError, match="compute='float16'"):
        mode.compile_cached(model, compute="float16")
    with pytest.raises(ValueError, match="backend 'torch' computes in its weights' dtype"):
        mode.compile_cached(model, backend="torch", weights="float32", compute="bfloat16")
    assert mode.compile_cached(model, compute="int8").weights == "int8"     # its own format
    with pytest.raises(ValueError, match="compute precision must be"):
        native.PackedLinear(torch.randn(4, 4), "int8", "int4")
    with pytest.raises(ValueError, match="needs weights='bfloat16'"):
        native.PackedExperts(torch.randn(2, 8, 4), torch.zeros(2, 8), torch.randn(2, 4, 4),
                             "float32", "bfloat16")
    with pytest.raises(ValueError, match="activations must be finite"):
        native.PackedLinear(torch.randn(4, 4), "int8", "int8")(torch.full((2, 4), float("nan")))


@pytest.mark.filterwarnings("ignore:compute=.*scalar reference kernel:RuntimeWarning")
@pytest.mark.parametrize("compute", ["bfloat16", "int8"])
def test_sampling_at_each_compute_precision_stays_near_the_reference(compute):
    cfg = tiny_config(n_layers=3, embed_dim=64)
    model = trained_like(mode.MoDE(cfg))
    cond = random_cond(cfg, 2)
    noise = torch.randn(2, cfg.action_horizon, cfg.action_dim)
    ref = mode.sample(model, cond, noise)
    outs = []
    for isa in ISAS:
        native.set_kernel_isa(isa)
        try:
            outs.append(mode.compile_cached(model, compute=compute).sample(cond, noise))
        finally:
            native.set_kernel_isa("auto")
    for out in outs:
        rel = ((out - ref).norm() / ref.norm()).item()
        assert rel < (2e-2 if compute == "bfloat16" else 5e-2), rel


def test_a_dot_precision_without_its_instructions_warns():
    """The scalar reference is the only int8 / bf16 dot kernel at the generic level: choosing it
    there is allowed (it is exact) but said out loud, since compute='float32' would be faster."""
    model = mode.MoDE(tiny_config()).eval()
    native.set_kernel_isa("generic")
    try:
        assert native.dot_kernel("int8") == native.dot_kernel("bfloat16") == "generic"
        with pytest.warns(RuntimeWarning, match="scalar reference kernel"):
            mode.compile_cached(model, compute="int8")
    finally:
        native.set_kernel_isa("auto")
    assert native.dot_kernel("float32") == native.kernel_isa()
    if "amx" in ISAS:
        assert native.dot_kernel("bfloat16") == "amx"
        import warnings
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            mode.compile_cached(model, compute="bfloat16")
