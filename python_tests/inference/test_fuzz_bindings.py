"""Property-based fuzzing of mode._C: any argument either works or raises TypeError/ValueError;
the interpreter never crashes (a crash would take pytest down with it)."""

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mode import _C

DTYPES = [np.float32, np.float64, np.int64, np.int32, np.uint8, np.bool_]


@st.composite
def arrays(draw, max_dims=4):
    """Small arrays of any dtype and rank, sometimes non-contiguous or misaligned."""
    shape = tuple(draw(st.lists(st.integers(0, 5), min_size=0, max_size=max_dims)))
    dtype = draw(st.sampled_from(DTYPES))
    a = np.ones(shape, dtype=dtype)
    kind = draw(st.sampled_from(["plain", "transposed", "strided", "misaligned"]))
    if kind == "transposed" and a.ndim >= 2:
        a = a.T
    elif kind == "strided" and a.ndim >= 1:
        a = np.repeat(a, 2, axis=0)[::2]
    elif kind == "misaligned" and a.size and a.itemsize > 1:
        raw = np.zeros(a.nbytes + 1, np.uint8)[1:]
        a = raw.view(a.dtype).reshape(a.shape)
    return a


def valid_bank(E=2, D=4, H=3):
    return (np.ones((E, 2 * H, D), np.float32), np.ones((E, 2 * H), np.float32),
            np.ones((E, D, H), np.float32))


def survives(fn, *args, **kwargs):
    try:
        fn(*args, **kwargs)
    except (TypeError, ValueError):
        pass


FUZZ = settings(max_examples=150, deadline=None, suppress_health_check=list(HealthCheck))


@FUZZ
@given(x=arrays(), w_in=arrays(), b_in=arrays(), w_out=arrays(), ids=arrays(), w=arrays(),
       threads=st.integers(-3, 3000))
def test_fuzz_swiglu_experts_ref(x, w_in, b_in, w_out, ids, w, threads):
    survives(_C.swiglu_experts_ref, x, w_in, b_in, w_out, ids, w, threads)
    survives(_C.swiglu_experts_ref, x, *valid_bank(), ids, w, threads)


@FUZZ
@given(weight=arrays(), x=arrays(), bias=st.one_of(st.none(), arrays()),
       dtype=st.sampled_from(["float32", "bfloat16", "int8", ""]), threads=st.integers(-3, 3000))
def test_fuzz_packed_linear(weight, x, bias, dtype, threads):
    try:
        lin = _C.PackedLinear(weight, dtype)
    except (TypeError, ValueError):
        lin = _C.PackedLinear(np.ones((3, 5), np.float32))
    survives(lin.forward, x, bias, threads)


@FUZZ
@given(bank=st.tuples(arrays(), arrays(), arrays()), x=arrays(), ids=arrays(), w=arrays(),
       threads=st.integers(-3, 3000))
def test_fuzz_packed_experts(bank, x, ids, w, threads):
    try:
        experts = _C.PackedExperts(*bank)
    except (TypeError, ValueError):
        experts = _C.PackedExperts(*valid_bank())
    survives(experts.forward, x, ids, w, threads)
    survives(experts.forward, np.ones((2, 4), np.float32), ids, w, threads)


@FUZZ
@given(parts=st.lists(arrays(max_dims=3), min_size=10, max_size=10), heads=st.integers(-2, 5),
       step=st.integers(-2, 4), batch=st.integers(-1, 3), tokens=st.integers(-1, 4),
       shift=st.booleans(), shared=st.booleans())
def test_fuzz_cached_block(parts, heads, step, batch, tokens, shift, shared):
    S, D, k = 2, 4, 2
    good = dict(qkv_w=np.ones((3 * D, D), np.float32), proj_w=np.ones((D, D), np.float32),
                experts=valid_bank(D=D), shared=valid_bank(E=1, D=D) if shared else None,
                q_gain=np.ones(2, np.float32), k_gain=np.ones(2, np.float32),
                attn_gain=np.ones((S, D), np.float32), qkv_bias=np.zeros((S, 3 * D), np.float32),
                mlp_gain=np.ones((S, D), np.float32),
                mlp_shift=np.zeros((S, D), np.float32) if shift else None,
                ids=np.zeros((S, k), np.int64) + np.arange(k), weights=np.full((S, k), 0.5, np.float32),
                n_heads=2, eps=1e-6, prenorm=True)
    names = ["qkv_w", "proj_w", "q_gain", "k_gain", "attn_gain", "qkv_bias", "mlp_gain",
             "mlp_shift", "ids", "weights"]
    # Replace one argument at a time with a fuzzed one (and the head count), then call forward.
    for name, bad in zip(names, parts):
        try:
            block = _C.CachedBlock(**{**good, name: bad, "n_heads": heads})
        except (TypeError, ValueError):
            continue
        survives(block.forward, np.ones((max(batch, 0) * max(tokens, 0), D), np.float32),
                 batch, tokens, step)
    block = _C.CachedBlock(**good)
    survives(block.forward, parts[0], batch, tokens, step)
    h = np.ones((6, D), np.float32)
    h.setflags(write=False)
    survives(block.forward, h, 2, 3, 0)
