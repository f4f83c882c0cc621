"""The dot-product compute precisions of the native kernels (compute="bfloat16": bf16 activations
into AVX2 FMA / VDPBF16PS / AMX; compute="int8": W8A8 into AVX2 VPMADDUBSW / AVX-VNNI /
AVX512-VNNI / AMX) on every ISA level this CPU runs and on every dot kernel forced, against plain
references: int8 bit for bit, bf16 to fp32 summation accuracy."""

from contextlib import contextmanager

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
# Every dot kernel of each precision, whether or not this CPU runs it (those it lacks are skipped
# with the reason, so a run says what it did not test).
DOT_KERNELS = {"bfloat16": ["generic", "avx2", "avx512_bf16", "amx"],
               "int8": ["generic", "avx2", "avx_vnni", "avx512_vnni", "amx"]}


def paths(compute: str) -> list[tuple[str, str]]:
    """Every way this CPU runs `compute`: each level with its own choice of kernel, then each
    dot kernel forced (e.g. plain AVX2 int8 on a CPU that would pick AVX-VNNI)."""
    return [("level", i) for i in ISAS] + \
        [("kernel", k) for k in native.available_dot_kernels(compute)]


@contextmanager
def running_on(compute: str, path: tuple[str, str]):
    kind, name = path
    if kind == "level":
        native.set_kernel_isa(name)
    else:
        native.set_dot_kernel(compute, name)
    try:
        yield
    finally:
        native.set_kernel_isa("auto")
        native.set_dot_kernel(compute, "auto")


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
    for path in paths("int8"):
        with running_on("int8", path):           # a weight keeps the kernels it is packed with
            lin = native.PackedLinear(w, "int8", "int8")
        got = lin(x, threads=threads)
        assert torch.equal(got, expected), path


@pytest.mark.parametrize("compute,kernel", [(c, k) for c, ks in DOT_KERNELS.items() for k in ks])
def test_each_dot_kernel_matches_the_reference_at_batch_1_to_14(compute, kernel):
    """Each kernel by name, over the row counts of one to fourteen tokens (every row tile and
    remainder of the 4-, 6-, 14- and 16-row kernels) and a K that is not a multiple of the
    padding."""
    if kernel not in native.available_dot_kernels(compute):
        pytest.skip(f"this CPU cannot run the {kernel} kernel (available: "
                    f"{native.available_dot_kernels(compute)})")
    g = torch.Generator().manual_seed(7)
    N, K = 40, 200
    w = torch.randn(N, K, generator=g)
    with running_on(compute, ("kernel", kernel)):
        assert native.dot_kernel(compute) == kernel
        lin = native.PackedLinear(w, compute, compute)
    assert lin.kernel == kernel                  # kept after the setting is back to auto
    for M in range(1, 15):
        x = torch.randn(M, K, generator=g)
        got = lin(x)
        if compute == "int8":
            qx, sx = quantize_rows(x)
            qw, sw = quantize_rows(w)
            s = (qx.long() @ qw.long().T).numpy().astype(np.float32)
            assert torch.equal(got, torch.from_numpy(s * (sx.numpy() * sw.numpy().T))), M
        else:
            ref = x.bfloat16().double() @ w.bfloat16().double().T
            torch.testing.assert_close(got.double(), ref, atol=1e-5 * (1 + K ** 0.5), rtol=1e-5)


@pytest.mark.parametrize("kernel", DOT_KERNELS["int8"])
def test_int8_sums_are_exact_at_the_extremes_of_the_int32_range(kernel):
    """K = 133120 (the largest the int32 sums allow) with every q at -127 or +127 against
    weights of +-127: the true sums reach +-127 * 127 * K = +-2147092480, just inside int32.
    AVX2's kernel multiplies |q| by w XOR sign(q), whose raw sum reaches 127 * 128 * K and
    wraps; its correction must bring back the exact value. Rows: all -127, all +127, and
    alternating signs (sums of 0)."""
    if kernel not in native.available_dot_kernels("int8"):
        pytest.skip(f"this CPU cannot run the {kernel} kernel")
    K = 133120
    w = torch.ones(3, K)
    w[1] = -1.0
    w[2, 1::2] = -1.0
    x = torch.ones(4, K)
    x[0] = -1.0
    x[2, ::2] = -1.0
    x[3, :7] = -0.5                          # q = -64 on 7 columns (rounding half away: 63.5)
    with running_on("int8", ("kernel", kernel)):
        lin = native.PackedLinear(w, "int8", "int8")
    got = lin(x)
    qx, sx = quantize_rows(x)
    qw, sw = quantize_rows(w)
    sums = qx.long() @ qw.long().T
    assert sums.abs().max().item() == 127 * 127 * K           # the extreme is reached
    expected = torch.from_numpy(sums.numpy().astype(np.float32) * (sx.numpy() * sw.numpy().T))
    assert torch.equal(got, expected), (got - expected).abs().max()


@settings(max_examples=30, deadline=None)
@given(M=st.integers(1, 40), N=st.integers(1, 50), K=st.integers(1, 300))
def test_bf16_compute_rounds_activations_and_weights_only(M, N, K):
    g = torch.Generator().manual_seed(M * 1000 + N * 10 + K)
    w, x = torch.randn(N, K, generator=g), torch.randn(M, K, generator=g)
    b = torch.randn(N, generator=g)
    ref = x.bfloat16().double() @ w.bfloat16().double().T + b.double()
    for path in paths("bfloat16"):
        with running_on("bfloat16", path):
            lin = native.PackedLinear(w, "bfloat16", "bfloat16")
        assert lin._impl.layout == "pairs"
        got = lin(x, b)
        torch.testing.assert_close(got.double(), ref, atol=1e-5 * (1 + K ** 0.5), rtol=1e-5)


@pytest.mark.parametrize("compute", ["bfloat16", "int8"])
def test_experts_agree_across_levels_and_stay_near_fp32(compute):
    E, D, H = 4, 96, 200
    g = torch.Generator().manual_seed(0)
    w_in, b_in = torch.randn(E, 2 * H, D, generator=g) / D ** 0.5, 0.1 * torch.randn(E, 2 * H, generator=g)
    w_out = torch.randn(E, D, H, generator=g) / H ** 0.5
    x, ids, rw = torch.randn(14, D, generator=g), torch.tensor([2, 0]), torch.tensor([0.7, 0.3])
    fp32 = native.PackedExperts(w_in, b_in, w_out)(x, ids, rw)
    outs = {}
    for path in paths(compute):
        with running_on(compute, path):
            packed = native.PackedExperts(w_in, b_in, w_out, compute, compute)
        outs[path] = packed(x, ids, rw)
    ref = rounded_experts_reference(x, w_in, b_in, w_out, ids, rw, compute)
    for path, out in outs.items():
        # Against a reference that rounds the activations (and weights) as the kernels do: what
        # is left is fp32 summation order and the SiLU's expf, and, rarely, a hidden activation
        # that lands on the other side of a rounding boundary (one quantum of one unit).
        err = ((out.double() - ref).abs().max() / ref.abs().max()).item()
        assert err < 2e-4, (path, err)
        rel = ((out - fp32).norm() / fp32.norm()).item()
        assert rel < (1e-2 if compute == "bfloat16" else 3e-2), (path, rel)


def rounded_experts_reference(x, w_in, b_in, w_out, ids, rw, compute):
    """The experts with activations and weights rounded as the kernels round them: bf16 (round
    to nearest even) or int8 per row (quantize_rows), products and sums in float64."""
    def rnd(t):
        if compute == "bfloat16":
            return t.bfloat16().double()
        q, s = quantize_rows(t)
        return q.double() * s.double()
    H = w_in.shape[1] // 2
    xr, out = rnd(x), torch.zeros(x.shape[0], w_in.shape[2], dtype=torch.float64)
    for e, weight in zip(ids.tolist(), rw.tolist()):
        up = xr @ rnd(w_in[e]).T + b_in[e].double()
        hidden = weight * up[:, :H] * torch.nn.functional.silu(up[:, H:])
        out += rnd(hidden.float()) @ rnd(w_out[e]).T
    return out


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
    for path in paths(compute):
        with running_on(compute, path):
            outs.append(mode.compile_cached(model, compute=compute).sample(cond, noise))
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
    if "avx2" in ISAS:                 # every CPU with AVX2 has a vector kernel for both
        native.set_kernel_isa("avx2")
        try:
            assert native.dot_kernel("bfloat16") == "avx2"
            assert native.dot_kernel("int8") == ("avx_vnni" if "avx_vnni" in
                                                 native.available_dot_kernels("int8") else "avx2")
        finally:
            native.set_kernel_isa("auto")
    if "amx" in ISAS:
        assert native.dot_kernel("bfloat16") == "amx"
        import warnings
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            mode.compile_cached(model, compute="bfloat16")


def test_forcing_a_dot_kernel_is_checked():
    with pytest.raises(ValueError, match="unknown dot kernel 'avx3'"):
        native.set_dot_kernel("int8", "avx3")
    with pytest.raises(ValueError, match="unknown dot kernel 'avx_vnni'"):
        native.set_dot_kernel("bfloat16", "avx_vnni")          # AVX-VNNI has no bf16 product
    with pytest.raises(ValueError, match="compute='float32' has no dot kernel"):
        native.set_dot_kernel("float32", "avx2")
    missing = [k for k in DOT_KERNELS["int8"] if k not in native.available_dot_kernels("int8")]
    if missing:
        with pytest.raises(ValueError, match="this CPU cannot run"):
            native.set_dot_kernel("int8", missing[0])
    assert native.available_dot_kernels("int8")[0] == "generic"


@pytest.mark.filterwarnings("ignore:compute=.*scalar reference kernel:RuntimeWarning")
def test_the_int8_dot_kernel_never_changes_a_sampled_chunk():
    """At one kernel level, every int8 dot kernel gives the same bits (exact int32 sums, one
    scaling rule), so a whole W8A8 chunk is bitwise the same whichever of them runs: what the
    accuracy runs measured for one int8 kernel holds for all of them."""
    cfg = tiny_config(n_layers=3, embed_dim=64)
    model = trained_like(mode.MoDE(cfg))
    cond = random_cond(cfg, 2)
    noise = torch.randn(2, cfg.action_horizon, cfg.action_dim)
    chunks = {}
    for kernel in native.available_dot_kernels("int8"):
        with running_on("int8", ("kernel", kernel)):
            chunks[kernel] = mode.compile_cached(model, compute="int8").sample(cond, noise)
    first = next(iter(chunks.values()))
    for kernel, chunk in chunks.items():
        assert torch.equal(chunk, first), kernel
