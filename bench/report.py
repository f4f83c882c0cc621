"""Render bench/results/inference.json (or train.json, from bench_train.py) as the Markdown
tables of bench/README.md.

  python bench/report.py [bench/results/inference.json]
  python bench/report.py bench/results/train.json
"""

from __future__ import annotations

import json
import sys
from pathlib import Path


def ms(timing: dict | None) -> str:
    if not timing:
        return ""
    return f"{timing['median_s'] * 1e3:.1f} ({timing['p25_s'] * 1e3:.1f}-{timing['p75_s'] * 1e3:.1f})"


def cpu_line(cpu) -> str:
    """The CPU as the JSON records it: a dict (model, flags; since 2026-12-16) or a string."""
    if isinstance(cpu, dict):
        return f"{cpu['model']} ({', '.join(cpu['flags'])})"
    return cpu or "CPU"


def train_tables(result: dict) -> None:
    m = result["machine"]
    print(f"Machine: {cpu_line(m['cpu'])}, torch {m['torch']}, CUDA device "
          f"{m['cuda'] or 'none'}.\n")
    print("| device | preset | observations | batch | DataLoader workers | steps/s | samples/s | "
          "s/step |")
    print("| --- | --- | --- | ---: | ---: | ---: | ---: | ---: |")
    for r in result["rows"]:
        print(f"| {r['device']} | {r['preset']} | {r['obs']} | {r['batch_size']} | "
              f"{r['num_workers']} | {r['steps_per_s']:.2f} | {r['samples_per_s']:.1f} | "
              f"{r['step_s_median']:.2f} |")


def main(path: str) -> None:
    result = json.loads(Path(path).read_text())
    if result["rows"] and "steps_per_s" in result["rows"][0]:
        return train_tables(result)
    m = result["machine"]
    print(f"Machine: {cpu_line(m['cpu'])}, {m['threads']} threads, torch {m['torch']}, kernel "
          f"ISA {m['kernel_isa']}; measured in the same run: read {m['read_GBps']:.1f} GB/s, fp32 "
          f"GEMM {m['gemm_fp32_GFLOPs']:.1f} GFLOP/s, bf16 GEMM {m['gemm_bf16_GFLOPs']:.1f} "
          "GFLOP/s.\n")
    for preset in sorted({r["preset"] for r in result["rows"]}, reverse=True):
        print(f"### {preset} preset\n")
        print("| batch | method | ms/step (p25-p75) | ms/chunk (p25-p75) | GFLOP/s | % fp32 GEMM peak "
              "| weight GB/s (% read) | max abs err vs uncached | peak RSS MB |")
        print("| --- | --- | --- | --- | --- | --- | --- | --- | --- |")
        for r in result["rows"]:
            if r["preset"] != preset or "method" not in r:
                continue
            if "step" not in r:
                print(f"| {r['batch']} | {r['method']} | {r.get('skipped') or r.get('failed')} "
                      "| | | | | | |")
                continue
            err = r.get("max_abs_err_vs_uncached")
            pct = r["GFLOPs"] / m["gemm_fp32_GFLOPs"] * 100
            bw = f"{r['GBps']:.1f} ({r['fraction_of_read_bw'] * 100:.0f}%)" if "GBps" in r else ""
            print(f"| {r['batch']} | {r['method']} | {ms(r['step'])} | {ms(r.get('chunk'))} | "
                  f"{r['GFLOPs']:.1f} | {pct:.0f}% | {bw} | {'' if err is None else f'{err:.1e}'} | "
                  f"{r['peak_rss_mb']:.0f} |")
        print()
    if result.get("paper_claim"):
        print("### The paper's caching claim beside this run\n")
        print("| preset | batch | FLOPs uncached | FLOPs cached | saving (paper: > 80%) | "
              "cached PyTorch | fused PyTorch | native fp32 | paper |")
        print("| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |")
        for r in result["paper_claim"]:
            speed = [f"{r[f'speedup_{m}']:.2f}x ({r[f'speedup_{m}_timing']})"
                     if f"speedup_{m}" in r else "" for m in
                     ("cached_torch_fp32", "fused_torch_fp32", "native_fp32")]
            print(f"| {r['preset']} | {r['batch']} | {r['flops_uncached'] / 1e9:.2f} G | "
                  f"{r['flops_cached'] / 1e9:.2f} G | {r['flop_saving']:.1%} | "
                  + " | ".join(speed) + " | 2x |")
        print()
    print("### Speed-ups (same run)\n")
    print("| preset | batch | method | vs | per step | per chunk |")
    print("| --- | --- | --- | --- | --- | --- |")
    for r in result["ratios"]:
        chunk = f"{r['speedup_chunk']:.2f}x" if "speedup_chunk" in r else ""
        print(f"| {r['preset']} | {r['batch']} | {r['method']} | {r['vs']} | "
              f"{r['speedup_step']:.2f}x | {chunk} |")


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else str(Path(__file__).parent / "results" / "inference.json"))
