"""A compile_cached chunk on the calling thread against the same chunk on a background thread
(AsyncPolicy's worker), nothing else running: the RTC issue's background-thread slowdown.

Three ways per round, interleaved so the machine's drift hits all of them: "main" (the calling
thread), "background, caller waits" (a ThreadPoolExecutor worker, the caller blocked on the
future), "background, caller polls" (the caller sleeps 1 ms at a time and checks the future, as
a control loop would between steps).

  python bench/bench_thread.py [--presets small paper] [--rounds 3] [--chunks 5] [--out ...]
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import torch

import mode
from mode.bench import bench_model, cpu_info


def measure(preset: str, rounds: int, chunks: int) -> dict:
    cfg, model, cond, noise = bench_model(preset, 1)
    fast = mode.compile_cached(model, precision="float32", threads=torch.get_num_threads())

    def chunk() -> float:
        t = time.perf_counter()
        fast.sample(cond, noise)
        return time.perf_counter() - t

    def polled() -> float:
        t = time.perf_counter()
        future = pool.submit(fast.sample, cond, noise)
        while not future.done():
            time.sleep(0.001)
        future.result()
        return time.perf_counter() - t

    pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="mode-async")
    chunk(), pool.submit(chunk).result(), polled()                   # warm both threads
    out: dict[str, list[float]] = {"main": [], "background_wait": [], "background_poll": []}
    for _ in range(rounds):
        out["main"].append(statistics.median(chunk() for _ in range(chunks)))
        out["background_wait"].append(statistics.median(pool.submit(chunk).result()
                                                        for _ in range(chunks)))
        out["background_poll"].append(statistics.median(polled() for _ in range(chunks)))
    pool.shutdown()
    ms = {k: [1e3 * v for v in vs] for k, vs in out.items()}
    main = statistics.median(ms["main"])
    return {"preset": preset, "rounds_ms": ms,
            "median_ms": {k: statistics.median(v) for k, v in ms.items()},
            "vs_main": {k: statistics.median(v) / main for k, v in ms.items()}}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--presets", nargs="+", default=["small", "paper"])
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--chunks", type=int, default=5)
    p.add_argument("--out", default=None)
    args = p.parse_args(argv)
    rows = [measure(preset, args.rounds, args.chunks) for preset in args.presets]
    for r in rows:
        print(f"{r['preset']:6s} " + ", ".join(f"{k} {v:.1f} ms ({r['vs_main'][k]:.2f}x)"
                                               for k, v in r["median_ms"].items()), flush=True)
    head = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True,
                          cwd=Path(__file__).parent).stdout.strip()
    out = Path(args.out or Path(__file__).parent / "results" / "thread.json")
    out.write_text(json.dumps({"cpu": cpu_info(), "commit": head, "threads":
                               torch.get_num_threads(), "rows": rows}, indent=1) + "\n")
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
