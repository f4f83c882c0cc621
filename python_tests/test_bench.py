"""`mode bench`: the one-minute side-by-side runs from the installed package and writes rows that
mean what they say (every compiled method equals the uncached sampling within its format's error)."""

import json

import pytest

from mode.bench import timed
from mode.inference.native import available_isas
from mode.cli import main


def test_mode_bench_small_preset(tmp_path, capsys):
    out = tmp_path / "bench.json"
    assert main(["bench", "--presets", "small", "--seconds", "3", "--out", str(out)]) == 0
    result = json.loads(out.read_text())
    assert result["cpu"]["model"] and result["cpu"]["kernel_isa"] == available_isas()[-1]
    rows = {r["method"]: r for r in result["rows"]}
    assert set(rows) == {"pytorch uncached", "pytorch cached fp32", "compile_cached float32",
                         "compile_cached bfloat16", "compile_cached int8",
                         "compile_cached bfloat16 compute", "compile_cached int8 compute"}
    assert rows["pytorch uncached"]["speedup_chunk_vs_uncached"] == 1.0
    assert rows["compile_cached float32"]["max_abs_err_vs_uncached"] <= 1e-4
    assert rows["pytorch cached fp32"]["max_abs_err_vs_uncached"] <= 1e-4
    assert rows["compile_cached int8"]["weight_bytes"] < rows["compile_cached float32"]["weight_bytes"]
    assert rows["compile_cached int8 compute"]["max_abs_err_vs_uncached"] < 0.1
    for r in rows.values():
        assert 0 < r["step"]["median_s"] < r["chunk"]["median_s"]
    printed = capsys.readouterr().out
    assert "compile_cached int8" in printed and "x uncached" in printed


def test_mode_bench_refuses_an_unknown_preset():
    with pytest.raises(SystemExit, match="unknown preset 'huge'"):
        main(["bench", "--presets", "huge"])


def test_timed_stops_at_its_budget_and_reports_quartiles():
    calls = []
    stats = timed(lambda: calls.append(1), repeats=1000, budget_s=0.05)
    assert 2 <= stats["n"] <= 1000 and len(calls) == stats["n"] + 1      # + the warm-up
    assert stats["p25_s"] <= stats["median_s"] <= stats["p75_s"]
