"""Every (weights, compute, kernel level[, dot kernel]) of compile_cached in one process, same
weights: the A/B of the kernel levels on one CPU (a level is forced with set_kernel_isa, as
MODE_KERNEL_ISA would; a dot kernel with set_dot_kernel).

  python bench/bench_levels.py paper 1 float32/float32/avx2,float32/float32/avx512,... out.json
  python bench/bench_levels.py paper 1 float32/float32/avx2,int8/int8/avx2/avx2,... out.json

Each combination is weights/compute/level or weights/compute/level/kernel (the dot kernel of
compute bfloat16 / int8, e.g. plain AVX2 int8 on a CPU whose avx2 level would pick AVX-VNNI);
rows: ms per repeated step (step 5) and per 10-step chunk (medians), written as JSON with the CPU.
"""

from __future__ import annotations

import json
import sys

import torch

import mode
from mode.bench import STEP, bench_model, cpu_info, step_and_chunk, timed
from mode.diffusion import get_sigmas
from mode.inference import native


def main(argv: list[str]) -> int:
    preset, batch = argv[0], int(argv[1])
    combos = [c.split("/") for c in argv[2].split(",")]
    cfg, model, cond, noise = bench_model(preset, batch)
    sigma = float(get_sigmas("exponential", 10)[STEP])
    rows = []
    for combo in combos:
        weights, compute, isa = combo[:3]
        native.set_kernel_isa(isa)
        if len(combo) > 3:
            native.set_dot_kernel(compute, combo[3])
        fast = mode.compile_cached(model, weights=weights, compute=compute,
                                   threads=torch.get_num_threads())
        kernel = native.dot_kernel(compute)
        step, chunk = step_and_chunk(model, fast, cond, noise, STEP, sigma)
        s, c = timed(step, 10, 6)["median_s"], timed(chunk, 5, 10)["median_s"]
        print(f"{preset} B={batch} weights={weights:9s} compute={compute:9s} {isa:7s} "
              f"{kernel:12s} {s * 1e3:8.2f} ms/step {c * 1e3:8.1f} ms/chunk", flush=True)
        rows.append(dict(weights=weights, compute=compute, isa=isa, kernel=kernel,
                         step_ms=s * 1e3, chunk_ms=c * 1e3))
        del fast
        for dot in ("bfloat16", "int8"):
            native.set_dot_kernel(dot, "auto")
    native.set_kernel_isa("auto")
    if len(argv) > 3:
        with open(argv[3], "w") as f:
            json.dump({"cpu": cpu_info(), "preset": preset, "batch": batch, "rows": rows}, f,
                      indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
