"""Property-based fuzzing of mode._C: any argument either works or raises TypeError/ValueError
whose message names the argument (or the rule) it broke; the interpreter never crashes (a crash
would take pytest down with it). Arguments are arrays of any dtype and rank (non-contiguous,
misaligned, read-only), Python lists (ragged ones included), scalars, strings and None."""

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mode import _C

DTYPES = [np.float32, np.float64, np.int64, np.int32, np.uint8, np.bool_]
# pybind11's own refusal of an argument of the wrong type lists the signature, names included.
PYBIND = "incompatible function arguments"


@st.composite
def arrays(draw, max_dims=4):
    """Small arrays of any dtype and rank, sometimes non-contiguous, misaligned or read-only."""
    shape = tuple(draw(st.lists(st.integers(0, 5), min_size=0, max_size=max_dims)))
    dtype = draw(st.sampled_from(DTYPES))
    a = np.ones(shape, dtype=dtype)
    kind = draw(st.sampled_from(["plain", "transposed", "strided", "misaligned", "readonly"]))
    if kind == "transposed" and a.ndim >= 2:
        a = a.T
    elif kind == "strided" and a.ndim >= 1:
        a = np.repeat(a, 2, axis=0)[::2]
    elif kind == "misaligned" and a.size and a.itemsize > 1:
        raw = np.zeros(a.nbytes + 1, np.uint8)[1:]
        a = raw.view(a.dtype).reshape(a.shape)
    elif kind == "readonly":
        a.setflags(write=False)
    return a


ragged = st.sampled_from([[[0.0], [0.0, 0.0]], [[1.0, 2.0], [3.0]], [[[0.0]], [0.0]]])
lists = st.recursive(st.floats(-2, 2) | st.integers(-2, 2), lambda c: st.lists(c, max_size=4),
                     max_leaves=12)
values = st.one_of(arrays(), arrays(), lists, ragged, st.none(), st.text(max_size=3),
                   st.floats(allow_nan=True), st.integers(-5, 5))


def survives(fn, *args, allowed):
    """fn(*args) works or raises TypeError/ValueError naming one of `allowed`."""
    try:
        fn(*args)
    except (TypeError, ValueError) as err:
        message = str(err)
        assert any(a in message for a in (*allowed, PYBIND)), \
            f"{type(err).__name__} that names none of {allowed}: {message}"


FUZZ = settings(max_examples=150, deadline=None, suppress_health_check=list(HealthCheck))


def valid_bank(E=2, D=4, H=3):
    return (np.ones((E, 2 * H, D), np.float32), np.ones((E, 2 * H), np.float32),
            np.ones((E, D, H), np.float32))


BANK = ("w_in", "b_in", "w_out")
EXPERT_RULES = ("ids", "weights", "expert id", "router weight", "n_experts", "num_threads")


@FUZZ
@given(x=values, w_in=values, b_in=values, w_out=values, ids=values, w=values,
       threads=st.integers(-3, 3000))
def test_fuzz_swiglu_experts_ref(x, w_in, b_in, w_out, ids, w, threads):
    survives(_C.swiglu_experts_ref, x, w_in, b_in, w_out, ids, w, threads,
             allowed=("x", *BANK, *EXPERT_RULES))
    survives(_C.swiglu_experts_ref, x, *valid_bank(), ids, w, threads,
             allowed=("x", *EXPERT_RULES))


@FUZZ
@given(weight=values, x=values, bias=values,
       dtype=st.sampled_from(["float32", "bfloat16", "int8", ""]),
       compute=st.sampled_from(["float32", "bfloat16", "int8", "fp8"]),
       threads=st.integers(-3, 3000))
def test_fuzz_packed_linear(weight, x, bias, dtype, compute, threads):
    try:
        lin = _C.PackedLinear(weight, dtype, compute)
    except (TypeError, ValueError) as err:
        assert any(a in str(err) for a in ("weight", "compute", PYBIND)), str(err)
        lin = _C.PackedLinear(np.ones((3, 5), np.float32))
    survives(lin.forward, x, bias, threads, allowed=("x", "bias", "num_threads"))


@FUZZ
@given(bank=st.tuples(values, values, values), x=values, ids=values, w=values,
       threads=st.integers(-3, 3000))
def test_fuzz_packed_experts(bank, x, ids, w, threads):
    try:
        experts = _C.PackedExperts(*bank)
    except (TypeError, ValueError) as err:
        assert any(a in str(err) for a in (*BANK, PYBIND)), str(err)
        experts = _C.PackedExperts(*valid_bank())
    survives(experts.forward, x, ids, w, threads, allowed=("x", *EXPERT_RULES))
    survives(experts.forward, np.ones((2, 4), np.float32), ids, w, threads,
             allowed=EXPERT_RULES)


S, D, K = 2, 4, 2


def block_args(shift=True, shared=True):
    return dict(qkv_w=np.ones((3 * D, D), np.float32), proj_w=np.ones((D, D), np.float32),
                experts=valid_bank(D=D), shared=valid_bank(E=1, D=D) if shared else None,
                q_gain=np.ones(2, np.float32), k_gain=np.ones(2, np.float32),
                attn_gain=np.ones((S, D), np.float32), qkv_bias=np.zeros((S, 3 * D), np.float32),
                mlp_gain=np.ones((S, D), np.float32),
                mlp_shift=np.zeros((S, D), np.float32) if shift else None,
                ids=np.zeros((S, K), np.int64) + np.arange(K),
                weights=np.full((S, K), 0.5, np.float32), n_heads=2, eps=1e-6, prenorm=True)


BLOCK_RULES = ("n_heads", "eps", "dim", "expert id", "experts per step", "router weights",
               "weight format", "compute precision", "compute=")


@FUZZ
@given(parts=st.lists(values, min_size=12, max_size=12), heads=st.integers(-2, 5),
       eps=st.sampled_from([1e-6, 0.0, -1.0, float("nan"), float("inf")]),
       step=st.integers(-2, 4), batch=st.integers(-1, 3), tokens=st.integers(-1, 4),
       shift=st.booleans(), shared=st.booleans())
def test_fuzz_cached_block(parts, heads, eps, step, batch, tokens, shift, shared):
    good = block_args(shift, shared)
    names = ["qkv_w", "proj_w", "q_gain", "k_gain", "attn_gain", "qkv_bias", "mlp_gain",
             "mlp_shift", "ids", "weights", "experts", "shared"]
    # Replace one argument at a time with a fuzzed one (and the head count and eps), then call
    # forward.
    for name, bad in zip(names, parts):
        try:
            block = _C.CachedBlock(**{**good, name: bad, "n_heads": heads, "eps": eps})
        except (TypeError, ValueError) as err:
            allowed = (name, *BANK, *BLOCK_RULES, PYBIND)
            assert any(a in str(err) for a in allowed), f"{name}: {err}"
            continue
        survives(block.forward, np.ones((max(batch, 0) * max(tokens, 0), D), np.float32),
                 batch, tokens, step, allowed=("h", "step", "num_threads"))
    block = _C.CachedBlock(**good)
    survives(block.forward, parts[0], batch, tokens, step, allowed=("h", "step"))
    h = np.ones((6, D), np.float32)
    h.setflags(write=False)
    with pytest.raises(ValueError, match="h: must be writeable"):
        block.forward(h, 2, 3, 0)


H, A = 3, 2


def step_args(blocks):
    return dict(blocks=blocks, action_w=np.ones((D, A), np.float32),
                head_w=np.ones((A, D), np.float32), head_b=np.zeros(A, np.float32),
                noise_token=np.zeros((S, D), np.float32),
                action_pos=np.zeros((H, D), np.float32), norm_gain=np.ones(D, np.float32),
                c_skip=np.full(S, 0.5, np.float32), c_out=np.full(S, 0.5, np.float32),
                c_in=np.ones(S, np.float32), n_cond=2, eps=1e-6)


STEP_NAMES = ["action_w", "head_w", "head_b", "noise_token", "action_pos", "norm_gain", "c_skip",
              "c_out", "c_in"]


@FUZZ
@given(parts=st.lists(values, min_size=9, max_size=9), n_cond=st.integers(-2, 3),
       eps=st.sampled_from([1e-6, 0.0, -1.0, float("nan")]), x=values, cond=values,
       step=st.integers(-2, 4), threads=st.integers(-3, 3000),
       blocks=st.sampled_from(["good", "empty", "none", "mixed"]))
def test_fuzz_denoiser_step(parts, n_cond, eps, x, cond, step, threads, blocks):
    block = _C.CachedBlock(**block_args())
    other = _C.CachedBlock(**{**block_args(), "attn_gain": np.ones((S + 1, D), np.float32),
                              "qkv_bias": np.zeros((S + 1, 3 * D), np.float32),
                              "mlp_gain": np.ones((S + 1, D), np.float32),
                              "mlp_shift": None, "ids": np.zeros((S + 1, K), np.int64) + [0, 1],
                              "weights": np.full((S + 1, K), 0.5, np.float32)})
    chosen = {"good": [block, block], "empty": [], "none": [block, None],
              "mixed": [block, other]}[blocks]
    good = step_args([block, block])
    for name, bad in zip(STEP_NAMES, parts):
        try:
            _C.DenoiserStep(**{**good, "blocks": chosen, name: bad, "n_cond": n_cond,
                               "eps": eps})
        except (TypeError, ValueError) as err:
            allowed = (name, "blocks", "n_cond", "eps", "action_dim", PYBIND)
            assert any(a in str(err) for a in allowed), f"{name}: {err}"
    den = _C.DenoiserStep(**good)
    survives(den.forward, x, cond, step, threads, allowed=("x", "cond", "step", "num_threads"))
    survives(den.forward, np.ones((1, H, A), np.float32), cond, step, threads,
             allowed=("cond", "step", "num_threads"))
    out = den.forward(np.ones((2, H, A), np.float32), np.ones((2, 2, D), np.float32), 0)
    assert out.shape == (2, H, A) and np.isfinite(out).all()


@pytest.mark.parametrize("name, bad", [("mlp_shift", [[0.0], [0.0, 0.0]]),
                                       ("mlp_shift", [[0.0] * D, "ab"]),
                                       ("shared", ([[1.0], [1.0, 2.0]], None, None)),
                                       ("shared", [1, 2, 3]),
                                       ("experts", (np.ones(3), [[0.0], [0.0, 0.0]], None))])
def test_ragged_or_odd_objects_are_refused_by_name(name, bad):
    """A ragged list once killed the interpreter (a null array from array::ensure)."""
    with pytest.raises(TypeError, match=f"{name}|w_in|b_in|w_out|{PYBIND}"):
        _C.CachedBlock(**{**block_args(), name: bad})


def test_ragged_noise_token_is_refused_by_name():
    block = _C.CachedBlock(**block_args())
    with pytest.raises(TypeError, match="noise_token: expected a numeric array"):
        _C.DenoiserStep(**{**step_args([block]), "noise_token": [[0.0], [0.0, 0.0]]})
    with pytest.raises(TypeError, match="bias: expected a numeric array"):
        _C.PackedLinear(np.ones((3, 4), np.float32)).forward(
            np.ones((1, 4), np.float32), [[0.0], [1.0, 2.0]], 0)


@pytest.mark.parametrize("eps", [0.0, -1e-6, float("nan"), float("inf")])
def test_cached_block_refuses_a_bad_eps(eps):
    with pytest.raises(ValueError, match="eps must be positive and finite"):
        _C.CachedBlock(**{**block_args(), "eps": eps})


def test_forward_rows_message_survives_huge_sizes():
    """batch * tokens beyond int64 once overflowed inside the error message."""
    block = _C.CachedBlock(**block_args())
    with pytest.raises(ValueError, match=r"batch=3037000500, tokens=3037000500\), got 6"):
        block.forward(np.ones((6, D), np.float32), 3037000500, 3037000500, 0)
