"""bench/report.py: bench/README.md's tables are the committed JSON's program output, a table
edited by hand is caught, and the targets' verdicts follow the measured ratios."""

import importlib.util
from pathlib import Path

BENCH = Path(__file__).resolve().parents[1] / "bench"
_spec = importlib.util.spec_from_file_location("bench_report", BENCH / "report.py")
bench_report = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(bench_report)


def test_the_committed_readme_is_the_committed_results_output():
    assert bench_report.check(BENCH / "README.md") == 0


def test_a_cell_edited_by_hand_is_named(tmp_path, capsys):
    body = (BENCH / "README.md").read_text()
    start = body.index("<!-- BENCH:contention -->")
    cell = body.index("| compile_cached, pinned to 1 thread |", start)
    edited = body[:cell] + body[cell:].replace("68.1", "58.1", 1)
    readme = tmp_path / "README.md"
    readme.write_text(edited)
    assert bench_report.check(readme) == 1
    assert "contention" in capsys.readouterr().err


def fake_run(speedups: dict, chunks: dict, bw: float) -> dict:
    rows = [{"preset": p, "batch": 1, "method": m, "step": {"median_s": s / 10},
             "chunk": {"median_s": s}, "fraction_of_read_bw": bw}
            for (p, m), s in chunks.items()]
    ratios = [{"preset": "paper", "batch": b, "method": m, "vs": vs, f"speedup_{t}": v}
              for (b, m, vs, t), v in speedups.items()]
    return {"rows": rows, "ratios": ratios}


def test_targets_follow_the_ratios():
    speed = {(1, "native_bf16_compute", "compiled_bf16", "chunk"): 1.29,
             (1, "native_bf16", "compiled_bf16", "chunk"): 1.0,
             (1, "native_int8_compute", "compiled_bf16", "chunk"): 2.01,
             (8, "native_bf16_compute", "compiled_bf16", "step"): 1.31,
             (8, "native_int8_compute", "compiled_bf16", "step"): 1.0}
    paper = fake_run(speed, {("paper", "native_bf16_compute"): 0.3,
                             ("paper", "native_int8_compute"): 0.149}, 0.7)
    small = fake_run({}, {("small", "compiled_bf16"): 0.025, ("small", "native_fp32"): 0.01}, 0.5)
    lines = bench_report.isa_targets(paper, small).splitlines()
    assert lines[2].endswith("| missed |") and "1.29x" in lines[2]      # 1.29 < 1.3
    assert lines[3].endswith("| met |")                                  # 2.01 >= 2.0
    assert lines[4].endswith("bf16 met, int8 met |")                     # 70% counts
    assert lines[5].endswith("| met |")                                  # the best of the two
    assert "2.50x (native_fp32 against compiled_bf16) | met" in lines[6]
    assert "149 ms (native_int8_compute) | met" in lines[7]
