"""native.peak_rate: the register-only loops bench_floors.py takes its compute floor from run the
instructions they claim (the lane checksum equals its closed form) and refuse bad arguments."""

import math

import pytest

from mode.inference import native

MIXES = native.peak_mixes()
needs_mix = pytest.mark.skipif(not MIXES, reason="this CPU runs no peak mix (no AVX2)")


def test_checksum_closed_form_by_hand():
    # quads: rows a = 1 and -2, weights 3 and -5: 8 lanes x 4 a (3 - 5) per row = -64 + 128.
    assert native.peak_checksum("quads_avx2", 1, 1) == 64
    # rows: 12 chains x 8 lanes x (1 * 0.5).
    assert native.peak_checksum("rows_fma_avx2", 1, 1) == 48
    assert native.peak_checksum("quads_avx2", 1000, 2) == 1000 * 2 * 64


@needs_mix
@pytest.mark.parametrize("mix", MIXES)
@pytest.mark.parametrize("iterations,threads", [(1, 1), (777, 1), (1 << 16, 2)])
def test_the_loop_does_its_multiply_adds(mix, iterations, threads):
    r = native.peak_rate(mix, iterations, threads)
    assert 1 <= r["threads"] <= threads
    assert r["checksum"] == native.peak_checksum(mix, iterations, r["threads"])
    assert math.isfinite(r["macs_per_s"]) and r["macs_per_s"] > 0
    assert r["macs_per_iteration"] == {"quads_avx2": 128, "rows_fma_avx2": 96}[mix]


@needs_mix
def test_exactness_holds_to_the_iteration_bound():
    n = 1 << 24                       # the largest: fp32 half-integers and int32 lanes exact
    r = native.peak_rate("rows_fma_avx2", n, 1)
    assert r["checksum"] == native.peak_checksum("rows_fma_avx2", n, 1)


@pytest.mark.parametrize("args,message", [
    (("avx9000", 10, 1), "peak mix 'avx9000' is not one this CPU runs; choose from"),
    (("quads_avx2", 0, 1), r"iterations must be in \[1, 16777216\], got 0"),
    (("quads_avx2", (1 << 24) + 1, 1), "iterations must be in"),
    (("quads_avx2", 10, -1), "num_threads must be >= 0"),
])
def test_bad_arguments_are_named(args, message):
    if not MIXES and "avx9000" not in args[0]:
        pytest.skip("this CPU runs no peak mix: every mix is refused by name first")
    with pytest.raises(ValueError, match=message):
        native.peak_rate(*args)


def test_unknown_mix_checksum_is_refused():
    with pytest.raises(ValueError, match="unknown peak mix 'nope'"):
        native.peak_checksum("nope", 1, 1)
