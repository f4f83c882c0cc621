"""The native fp32 kernel against plain PyTorch references, and its argument checks."""

import os

import numpy as np

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

import mode
from mode import _C
from mode.inference import native as kernels
from conftest import random_cond, tiny_config
from mode.nn import SwiGLUExperts, swiglu_reference


def bank(E, D, H, seed=0):
    g = torch.Generator().manual_seed(seed)
    return (torch.randn(E, 2 * H, D, generator=g) / D ** 0.5, 0.1 * torch.randn(E, 2 * H, generator=g),
            torch.randn(E, D, H, generator=g) / H ** 0.5)


def loop_reference(x, w_in, b_in, w_out, ids, weights):
    """Sum over experts, one at a time, in float64."""
    x64 = x.double()
    out = torch.zeros_like(x64)
    H = w_out.shape[-1]
    for e, w in zip(ids.tolist(), weights.double()):
        h = x64 @ w_in[e].double().T + b_in[e].double()
        out += w * (h[:, :H] * torch.nn.functional.silu(h[:, H:])) @ w_out[e].double().T
    return out


@settings(max_examples=40, deadline=None)
@given(T=st.integers(0, 40), D=st.integers(1, 70), H=st.integers(1, 90), E=st.integers(1, 5),
       data=st.data())
def test_kernel_equals_references_on_random_shapes(T, D, H, E, data):
    k = data.draw(st.integers(1, E))
    ids = torch.tensor(data.draw(st.permutations(range(E)))[:k], dtype=torch.int64)
    weights = torch.tensor(data.draw(st.lists(st.floats(-2, 2, width=32), min_size=k, max_size=k)),
                           dtype=torch.float32)
    threads = data.draw(st.integers(1, 3))
    w_in, b_in, w_out = bank(E, D, H, seed=T + D)
    x = torch.randn(T, D)
    ref = loop_reference(x, w_in, b_in, w_out, ids, weights)
    got = kernels.swiglu_experts_ref(x, w_in, b_in, w_out, ids, weights, num_threads=threads)
    fused = swiglu_reference(x, w_in, b_in, w_out, ids, weights)
    assert got.shape == (T, D) and got.dtype == torch.float32
    tol = 1e-5 * (1 + ref.abs().max().item() if T else 1)
    torch.testing.assert_close(got.double(), ref, atol=tol, rtol=1e-4)
    torch.testing.assert_close(fused.double(), ref, atol=tol, rtol=1e-4)


def test_kernel_matches_the_moe_dispatch_at_paper_width_slice():
    experts = SwiGLUExperts(4, 256, 1024, dropout=0.0).eval()
    x = torch.randn(14, 256)
    ids, w = torch.tensor([3, 1]), torch.tensor([0.6, 0.4])
    loop = experts(x, ids.expand(14, 2), w.expand(14, 2))
    native = kernels.swiglu_experts_ref(x, experts.w_in, experts.b_in, experts.w_out, ids, w)
    torch.testing.assert_close(native, loop.detach(), atol=1e-5, rtol=1e-4)


def test_non_contiguous_activations_are_accepted():
    w_in, b_in, w_out = bank(3, 16, 8)
    x = torch.randn(16, 10).T                                     # [10, 16], transposed strides
    ids, w = torch.tensor([0, 2]), torch.tensor([0.5, 0.5])
    torch.testing.assert_close(kernels.swiglu_experts_ref(x, w_in, b_in, w_out, ids, w),
                               loop_reference(x, w_in, b_in, w_out, ids, w).float(),
                               atol=1e-5, rtol=1e-4)


def np_args(E=3, D=8, H=4, T=2, k=2):
    w_in, b_in, w_out = (t.numpy() for t in bank(E, D, H))
    return dict(x=np.ones((T, D), np.float32), w_in=w_in, b_in=b_in, w_out=w_out,
                ids=np.arange(k, dtype=np.int64), weights=np.full(k, 0.5, np.float32))


@pytest.mark.parametrize("change, error, match", [
    (dict(x=np.ones((2, 8), np.float64)), TypeError, "x: expected dtype float32"),
    (dict(ids=np.arange(2, dtype=np.int32)), TypeError, "ids: expected dtype int64"),
    (dict(x=np.ones((2, 7), np.float32)), ValueError, "x: dimension 1 must be 8"),
    (dict(x=np.ones((2, 8, 1), np.float32)), ValueError, "x: expected 2 dimensions"),
    (dict(b_in=np.ones((3, 7), np.float32)), ValueError, "b_in: dimension 1 must be 8"),
    (dict(w_out=np.ones((3, 8, 5), np.float32)), ValueError, "w_out: dimension 2 must be 4"),
    (dict(w_in=np.ones((3, 7, 8), np.float32)), ValueError, "must be even"),
    (dict(w_in=np.ones((0, 8, 8), np.float32)), ValueError, "must be positive"),
    (dict(ids=np.array([0, 3], np.int64)), ValueError, "expert id 3 out of range"),
    (dict(ids=np.array([-1, 0], np.int64)), ValueError, "out of range"),
    (dict(ids=np.zeros(0, np.int64), weights=np.zeros(0, np.float32)), ValueError, "between 1"),
    (dict(ids=np.arange(4, dtype=np.int64) % 3, weights=np.ones(4, np.float32)), ValueError, "between 1"),
    (dict(weights=np.array([np.nan, 1], np.float32)), ValueError, "not finite"),
    (dict(weights=np.ones(3, np.float32)), ValueError, "weights: dimension 0 must be 2"),
    (dict(x=np.ones((8, 2), np.float32).T), ValueError, "C-contiguous"),
    (dict(x=[[1.0] * 8]), TypeError, "incompatible function arguments"),
    (dict(x=None), TypeError, "incompatible function arguments"),
])
def test_binding_rejects_bad_arguments(change, error, match):
    args = np_args()
    args.update(change)
    with pytest.raises(error, match=match):
        _C.swiglu_experts_ref(**args, num_threads=1)


def test_binding_rejects_absurd_thread_counts():
    for threads in (-1, 100_000):
        with pytest.raises(ValueError, match="num_threads"):
            _C.swiglu_experts_ref(**np_args(), num_threads=threads)


def test_binding_rejects_misaligned_buffers():
    args = np_args()
    raw = np.zeros(2 * 8 * 4 + 1, np.uint8)[1:].view(np.float32).reshape(2, 8)
    assert not raw.flags.aligned
    args["x"] = raw
    with pytest.raises(ValueError, match="aligned"):
        _C.swiglu_experts_ref(**args)


def test_wrapper_checks_device_and_dtype():
    w_in, b_in, w_out = bank(2, 4, 4)
    ids, w = torch.tensor([0]), torch.tensor([1.0])
    with pytest.raises(TypeError, match="x: expected dtype torch.float32"):
        kernels.swiglu_experts_ref(torch.ones(1, 4, dtype=torch.bfloat16), w_in, b_in, w_out, ids, w)
    with pytest.raises(TypeError, match="expected a torch.Tensor"):
        kernels.swiglu_experts_ref(np.ones((1, 4), np.float32), w_in, b_in, w_out, ids, w)
    with pytest.raises(ValueError, match="C-contiguous"):
        kernels.swiglu_experts_ref(torch.ones(1, 4), w_in.transpose(1, 2), b_in, w_out, ids, w)


def test_build_info_and_a_single_openmp_runtime():
    info = mode.build_info()
    assert {"compiler", "compiled_isa", "cpu_features", "openmp", "omp_max_threads", "eigen"} <= set(info)
    assert int(info["omp_max_threads"]) >= 1 and info["eigen"].startswith("3.4")
    kernels.swiglu_experts_ref(torch.ones(2, 4), *bank(2, 4, 4), torch.tensor([0]), torch.tensor([1.0]))
    with open("/proc/self/maps") as maps:
        gomp = {line.split()[-1] for line in maps if "libgomp" in line}
    assert len(gomp) <= 1, f"two OpenMP runtimes loaded: {gomp}"


# ---- packed kernels (PackedLinear, PackedExperts): both ISAs against PyTorch references -------

def bf16_round(t):
    return t.to(torch.bfloat16).float()


def int8_round(t):
    """Per-row symmetric int8 as the packer does it: q = round(w * 127 / max|row|), w = q * s."""
    amax = t.abs().amax(dim=-1, keepdim=True)
    inv = torch.where(amax > 0, torch.tensor(127.0) / amax, torch.zeros_like(amax))
    q = torch.round(t * inv).clamp(-127, 127)
    return q * (amax / 127.0)


def stored(t, dtype):
    """The weights a packed kernel actually multiplies by."""
    return {"float32": lambda w: w, "bfloat16": bf16_round, "int8": int8_round}[dtype](t)


@settings(max_examples=25, deadline=None)
@given(M=st.integers(0, 30), N=st.integers(1, 70), K=st.integers(1, 300),
       dtype=st.sampled_from(["float32", "bfloat16", "int8"]), bias=st.booleans(),
       threads=st.integers(1, 3))
def test_packed_linear_equals_torch(M, N, K, dtype, bias, threads):
    old_threads = torch.get_num_threads()
    for isa_name in kernels.available_isas():
        kernels.set_kernel_isa(isa_name)
        try:
            w = torch.randn(N, K)
            b = torch.randn(N) if bias else None
            x = torch.randn(M, K)
            lin = kernels.PackedLinear(w, dtype)
            torch.set_num_threads(threads)
            got = lin(x, b)
            wr = stored(w, dtype)
            ref = x.double() @ wr.double().T + (b.double() if bias else 0)
            assert got.shape == (M, N)
            torch.testing.assert_close(got.double(), ref, atol=1e-4 * (1 + K ** 0.5), rtol=1e-4)
        finally:
            kernels.set_kernel_isa("auto")
            torch.set_num_threads(old_threads)


@settings(max_examples=25, deadline=None)
@given(T=st.integers(0, 40), D=st.integers(1, 70), H=st.integers(1, 90), E=st.integers(1, 4),
       dtype=st.sampled_from(["float32", "bfloat16", "int8"]), threads=st.integers(1, 3),
       data=st.data())
def test_packed_experts_equal_the_reference(T, D, H, E, dtype, threads, data):
    k = data.draw(st.integers(1, E))
    ids = torch.tensor(data.draw(st.permutations(range(E)))[:k], dtype=torch.int64)
    weights = torch.rand(k) + 0.1
    w_in, b_in, w_out = bank(E, D, H, seed=T * 7 + H)
    x = torch.randn(T, D)
    rounded = (stored(w_in, dtype), stored(w_out, dtype))
    ref = loop_reference(x, rounded[0], b_in, rounded[1], ids, weights)
    for isa_name in kernels.available_isas():
        kernels.set_kernel_isa(isa_name)
        try:
            packed = kernels.PackedExperts(w_in, b_in, w_out, dtype)
        finally:
            kernels.set_kernel_isa("auto")
        assert packed.kernel == isa_name or (isa_name == "amx" and packed.kernel == "avx512")
        got = packed(x, ids, weights, threads=threads)
        tol = 2e-5 * (1 + ref.abs().max().item() if T else 1)
        torch.testing.assert_close(got.double(), ref, atol=tol, rtol=1e-4)


def test_packed_bf16_error_against_fp32_is_small_and_stated():
    """bf16 weights (8-bit mantissa): measured relative error on a 1024-wide expert pair."""
    E, D, H = 2, 256, 1024
    w_in, b_in, w_out = bank(E, D, H)
    x = torch.randn(14, D)
    ids, w = torch.tensor([0, 1]), torch.tensor([0.6, 0.4])
    ref = loop_reference(x, w_in, b_in, w_out, ids, w)
    got = kernels.PackedExperts(w_in, b_in, w_out, "bfloat16")(x, ids, w).double()
    rel = ((got - ref).norm() / ref.norm()).item()
    assert rel < 8e-3          # bf16 rounding of each weight is ~2^-9 relative


def test_packed_int8_error_against_fp32_is_small_and_stated():
    """int8 weights, per-row scales: measured relative error on a 1024-wide expert pair (per
    weight the rounding error is at most half a step of max|row| / 127)."""
    E, D, H = 2, 256, 1024
    w_in, b_in, w_out = bank(E, D, H)
    x = torch.randn(14, D)
    ids, w = torch.tensor([0, 1]), torch.tensor([0.6, 0.4])
    ref = loop_reference(x, w_in, b_in, w_out, ids, w)
    packed = kernels.PackedExperts(w_in, b_in, w_out, "int8")
    got = packed(x, ids, w).double()
    rel = ((got - ref).norm() / ref.norm()).item()
    assert rel < 3e-2
    fp32 = kernels.PackedExperts(w_in, b_in, w_out, "float32")
    assert packed.nbytes < 0.3 * fp32.nbytes        # 1 byte per weight + row scales


def test_packed_kernels_reject_bad_input():
    lin = kernels.PackedLinear(torch.randn(8, 4))
    with pytest.raises(ValueError, match="x: dimension 1 must be 4"):
        lin(torch.randn(3, 5))
    with pytest.raises(ValueError, match="bias: dimension 0 must be 8"):
        lin(torch.randn(3, 4), torch.randn(7))
    with pytest.raises(ValueError, match="weight format must be"):
        kernels.PackedLinear(torch.randn(8, 4), "float16")
    with pytest.raises(ValueError, match="both dimensions must be positive"):
        kernels.PackedLinear(torch.randn(0, 4))
    experts = kernels.PackedExperts(*bank(3, 8, 4))
    with pytest.raises(ValueError, match="expert id 3 out of range"):
        experts(torch.randn(2, 8), torch.tensor([0, 3]), torch.tensor([0.5, 0.5]))
    with pytest.raises(ValueError, match="not finite"):
        experts(torch.randn(2, 8), torch.tensor([0, 1]), torch.tensor([float("inf"), 0.5]))
    with pytest.raises(TypeError, match="ids: expected dtype torch.int64"):
        experts(torch.randn(2, 8), torch.tensor([0, 1], dtype=torch.int32), torch.tensor([0.5, 0.5]))
    with pytest.raises(ValueError, match="isa must be"):
        kernels.set_kernel_isa("sse9")


def test_auto_level_follows_mode_kernel_isa(monkeypatch):
    """auto is the highest usable level, or MODE_KERNEL_ISA's when set (whatever the
    environment the tests run in)."""
    try:
        monkeypatch.delenv("MODE_KERNEL_ISA", raising=False)
        kernels.set_kernel_isa("auto")
        assert kernels.kernel_isa() == kernels.available_isas()[-1]      # the highest usable
        monkeypatch.setenv("MODE_KERNEL_ISA", "generic")
        kernels.set_kernel_isa("auto")
        assert kernels.kernel_isa() == "generic"
        monkeypatch.setenv("MODE_KERNEL_ISA", "sse9")
        with pytest.raises(ValueError, match="MODE_KERNEL_ISA must be 'auto', 'amx', 'avx512'"):
            kernels.set_kernel_isa("auto")
    finally:
        monkeypatch.delenv("MODE_KERNEL_ISA", raising=False)
        kernels.set_kernel_isa("auto")


def test_unknown_mode_kernel_isa_fails_the_import():
    """An unknown level in the environment is an ImportError listing the valid names, not a
    silent run on another level."""
    import os
    import subprocess
    import sys
    env = {**os.environ, "MODE_KERNEL_ISA": "sse9"}
    run = subprocess.run([sys.executable, "-c", "import mode"], env=env, capture_output=True,
                         text=True, cwd="/")
    assert run.returncode != 0
    assert "MODE_KERNEL_ISA must be 'auto', 'amx', 'avx512', 'avx2' or 'generic', got 'sse9'" \
        in run.stderr, run.stderr[-2000:]


def test_isa_levels_and_dispatch():
    """Every level compiled in is reported; the CPU's usable ones are a prefix of them; forcing a
    level the CPU cannot run is an error, not a fallback; auto picks the highest usable."""
    compiled, usable = kernels.compiled_isas(), kernels.available_isas()
    assert compiled[0] == "generic" and usable == compiled[:len(usable)]
    print(f"kernel levels compiled {compiled}, usable here {usable}; not runnable here: "
          f"{[i for i in compiled if i not in usable] or 'none'}")
    try:
        for isa in usable:
            kernels.set_kernel_isa(isa)
            assert kernels.kernel_isa() == isa
        for isa in (i for i in compiled if i not in usable):
            with pytest.raises(ValueError, match=f"cannot run the {isa} kernels"):
                kernels.set_kernel_isa(isa)
    finally:
        kernels.set_kernel_isa(os.environ.get("MODE_KERNEL_ISA") or "auto")
    info = kernels.build_info()
    assert info["kernel_isas_available"].split() == usable
    assert info["compiled_isa"] == "baseline"          # no global -m flags: loads on any x86-64


def test_packed_kernels_trace_under_torch_compile():
    """Registered as torch.library custom ops: a user's torch.compile keeps them in one graph."""
    w_in, b_in, w_out = bank(3, 16, 24)
    experts = kernels.PackedExperts(w_in, b_in, w_out)
    lin = kernels.PackedLinear(torch.randn(16, 16))
    ids, w = torch.tensor([2, 0]), torch.tensor([0.25, 0.75])

    def f(x):
        return experts(lin(x).relu(), ids, w) * 2

    x = torch.randn(5, 16)
    got = torch.compile(f, fullgraph=True, backend="eager")(x)
    torch.testing.assert_close(got, f(x))
    torch.library.opcheck(torch.ops.mode.packed_experts.default, (x, experts._handle, ids, w))


def test_a_packed_weight_keeps_the_kernels_it_was_packed_with():
    """The kernel set is chosen when a weight is packed and kept with it: switching the level
    afterwards changes neither the kernel a packed weight names nor a bit of its output, and a
    compile_cached model built at one level keeps sampling as it did there."""
    g = torch.Generator().manual_seed(11)
    w, x = torch.randn(40, 70, generator=g), torch.randn(5, 70, generator=g)
    cfg = tiny_config(n_layers=2)
    model = mode.MoDE(cfg).eval()
    cond = random_cond(cfg, 2)
    noise = torch.randn(2, cfg.action_horizon, cfg.action_dim)
    top = kernels.available_isas()[-1]
    try:
        kernels.set_kernel_isa("generic")
        lins = {c: kernels.PackedLinear(w, c, c) for c in ("float32", "bfloat16", "int8")}
        early = {c: lin(x) for c, lin in lins.items()}
        cached = mode.compile_cached(model, precision="float32")
        sampled = cached.sample(cond, noise)
        kernels.set_kernel_isa(top)
        for c, lin in lins.items():
            assert lin.kernel == "generic"
            assert torch.equal(lin(x), early[c]), c
            assert kernels.PackedLinear(w, c, c).kernel == kernels.dot_kernel(c)
        assert torch.equal(cached.sample(cond, noise), sampled)
    finally:
        kernels.set_kernel_isa("auto")
