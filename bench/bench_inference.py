"""Side-by-side MoDE inference on this CPU: uncached, cached PyTorch, torch.compile, native.

Every method runs in the same process and run, on the same model weights, input and thread count:
  uncached_eager        (i)    mode.sample on the MoDE model (router + loop over experts)
  cached_torch_fp32     (ii)   compile_cached(backend="torch"): the paper's cached fused MLP
  compiled_fp32         (iii)  torch.compile (inductor, freezing) of (ii)
  compiled_bf16         (iii-b) the same in bf16
  cached_torch_bf16     (iv)   (ii) in bf16, eager
  native_fp32           (v)    compile_cached (native packed kernels, fp32 weights)
  native_bf16           (vi)   compile_cached (native, bf16 weights)
  native_int8           (vi-b) compile_cached (native, int8 weights with per-row scales)
  native_bf16_compute   (vi-c) compile_cached(weights="bfloat16", compute="bfloat16"): bf16
                               activations too (AMX TDPBF16PS / AVX512-BF16 where the CPU has them)
  native_int8_compute   (vi-d) compile_cached(weights="int8", compute="int8"): W8A8 (AMX TDPBSSD /
                               AVX512-VNNI where the CPU has them)
  fused_torch_fp32      (ii-b) compile_cached(backend="torch") with the routed experts of each
                               (step, layer) merged into one SwiGLU (the paper's "single,
                               composite MLP"): two matmuls per layer instead of two per expert
  onnxruntime_fp32      (ix)   mode.export_onnx + onnxruntime (CPU provider, torch's thread
                               count): one graph, the step an input, routed experts in If nodes
  dense_active_*        (vii)  a dense transformer with MoDE's active parameters (eager / native)
  dense_total_*         (viii) a dense transformer with MoDE's total parameters (eager / native)
Two timings per method: a full 10-step sampling with the real route table (a different expert
pair per step, so the working set is all experts, as in use) and one denoising step repeated
(a fixed pair: the weights it touches can stay in cache). Medians with p25/p75 over repeats.

  python bench/bench_inference.py                       # default matrix (~40 min on 2 cores)
  python bench/bench_inference.py --presets small --batches 1 --methods native_fp32,cached_torch_fp32
Writes bench/results/inference.json and PNG plots (matplotlib, optional).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch
import torch.nn.functional as F

import mode
from mode.inference.folds import TorchCachedDenoiser
from mode.bench import bench_model as setup
from mode.bench import cpu_info, machine_peaks, step_and_chunk, timed, torch_compiled
from mode.diffusion import get_sigmas
from mode.eval import memory_mb

METHODS = ["uncached_eager", "cached_torch_fp32", "fused_torch_fp32", "compiled_fp32", "compiled_bf16",
           "cached_torch_bf16", "native_fp32", "native_bf16", "native_int8", "native_bf16_compute",
           "native_int8_compute", "onnxruntime_fp32", "dense_active_eager",
           "dense_active_native", "dense_total_eager", "dense_total_native"]
STEP = 5  # the repeated single step (a mid-schedule noise level)


def analytic(cfg: mode.MoDEConfig, batch: int) -> dict:
    """FLOPs and weight bytes of one cached forward (router excluded: it is precomputed)."""
    D, L, H, T = cfg.embed_dim, cfg.n_layers, cfg.expert_hidden, cfg.n_tokens
    experts = cfg.top_k                              # active experts per token, shared included
    per_token = L * (2 * 4 * D * D + experts * 2 * 3 * D * H)
    attention = L * batch * cfg.n_heads * 2 * 2 * cfg.head_dim * T * (T + 1) / 2  # causal QK, PV
    io = batch * (2 * cfg.goal_dim * D + 2 * cfg.n_obs_tokens * cfg.obs_dim * D
                  + cfg.action_horizon * 2 * (cfg.action_dim * D + D * cfg.action_dim))
    params = L * (4 * D * D + experts * (3 * D * H + 2 * H))
    return {"flops": batch * T * per_token + attention + io, "weight_params": params}


def flops_check(preset: str) -> dict:
    """Analytic FLOPs of one forward against torch.utils.flop_counter on the uncached model.

    The counter also sees the routers (not run when cached) and counts attention over the full
    T x T square, where the analytic count takes the causal triangle."""
    from torch.utils.flop_counter import FlopCounterMode
    cfg, model, cond, noise = setup(preset, 1)
    with torch.inference_mode(), FlopCounterMode(display=False) as counter:
        mode.EDM.for_model(model).denoise(model, noise, torch.full((1,), 0.5), cond)
    counted = counter.get_total_flops()
    analytic_flops = analytic(cfg, 1)["flops"]
    return {"preset": preset, "analytic": analytic_flops, "flop_counter": counted,
            "ratio": counted / analytic_flops}


def paper_claim(rows: list[dict], presets: list[str]) -> list[dict]:
    """The paper's caching claim (section 3.3: "reduces the FLOPs overhead by over 80% compared
    to standard MoE rollouts and makes it two times faster during inference") beside what this
    run measured: FLOPs of one forward by torch.utils.flop_counter, uncached (router and
    routed experts) against cached (the same model through the route table), and the speed-up
    of each cached PyTorch method and of the native one over the uncached sampler."""
    from torch.utils.flop_counter import FlopCounterMode
    keyed = {(r["preset"], r["batch"], r["method"]): r for r in rows if "step" in r}
    out = []
    for preset in presets:
        for batch in sorted({r["batch"] for r in rows if r.get("preset") == preset}):
            cfg, model, cond, noise = setup(preset, batch)
            fast = mode.compile_cached(model, backend="torch")
            with torch.inference_mode():
                with FlopCounterMode(display=False) as uncached:
                    mode.EDM.for_model(model).denoise(model, noise, torch.full((batch,), 0.5),
                                                      cond)
                ct = fast.denoiser.cond_tokens(cond)
                with FlopCounterMode(display=False) as cached:
                    fast.denoiser(noise, ct, STEP)
            row = {"preset": preset, "batch": batch,
                   "flops_uncached": uncached.get_total_flops(),
                   "flops_cached": cached.get_total_flops(), "claim_flop_saving": "> 0.80",
                   "claim_speedup": 2.0}
            row["flop_saving"] = 1 - row["flops_cached"] / row["flops_uncached"]
            base = keyed.get((preset, batch, "uncached_eager"))
            for method in ("cached_torch_fp32", "fused_torch_fp32", "native_fp32"):
                r = keyed.get((preset, batch, method))
                if base is None or r is None:
                    continue
                kind = "chunk" if "chunk" in r and "chunk" in base else "step"
                row[f"speedup_{method}"] = base[kind]["median_s"] / r[kind]["median_s"]
                row[f"speedup_{method}_timing"] = kind
            out.append(row)
    return out


def dense_twin(cfg: mode.MoDEConfig, which: str) -> mode.MoDE:
    """Dense transformer with MoDE's active (k experts) or total (E experts) MLP width."""
    ratio = cfg.mlp_ratio * (cfg.top_k if which == "active" else cfg.n_experts)
    return mode.MoDE(mode.MoDEConfig.from_dict({**cfg.to_dict(), "n_experts": 1, "top_k": 1,
                                                "mlp_ratio": ratio, "shared_expert": False}))


class FusedTorchCachedDenoiser(TorchCachedDenoiser):
    """The paper's cached fused MLP in PyTorch: the routed experts of each (step, layer) merged
    into one SwiGLU, their input weights concatenated (values, then gates) and their output
    weights side by side, the route weights applied to the hidden units; one merged copy per
    distinct (layer, expert set)."""

    def __init__(self, model: mode.MoDE, table) -> None:
        super().__init__(model, table, torch.float32)
        H = model.cfg.expert_hidden
        self.merged, self.scales = {}, {}
        for i in range(table.steps):
            for l in range(model.cfg.n_layers):
                ids = tuple(e for e, _ in self.routes[i][l])
                w_in, b_in = getattr(self, f"l{l}_w_in"), getattr(self, f"l{l}_b_in")
                w_out = getattr(self, f"l{l}_w_out")
                if (l, ids) not in self.merged:
                    self.merged[(l, ids)] = (
                        torch.cat([w_in[e][:H] for e in ids] + [w_in[e][H:] for e in ids]),
                        torch.cat([b_in[e][:H] for e in ids] + [b_in[e][H:] for e in ids]),
                        torch.cat([w_out[e] for e in ids], dim=1))
                self.scales[(i, l)] = (ids, torch.tensor([w for _, w in self.routes[i][l]])
                                       .repeat_interleave(H))

    def mixture(self, l: int, step: int, flat: torch.Tensor) -> torch.Tensor:
        ids, scale = self.scales[(step, l)]
        w_in, b_in, w_out = self.merged[(l, ids)]
        value, gate = F.linear(flat, w_in, b_in).chunk(2, dim=-1)
        return F.linear(value * F.silu(gate) * scale, w_out)


def build(method: str, model: mode.MoDE, dense: dict) -> tuple[object, mode.MoDE]:
    if method == "uncached_eager":
        return None, model
    if method == "fused_torch_fp32":
        fast = mode.compile_cached(model, backend="torch")
        fast.denoiser = FusedTorchCachedDenoiser(model, fast.table)
        return fast, model
    if method.startswith("dense_"):
        _, which, kind = method.split("_")
        twin = dense[which]
        return (None if kind == "eager" else mode.compile_cached(twin, threads=pinned(),
                                                                 precision="float32")), twin
    if method.startswith("compiled_"):
        return torch_compiled(model, "float32" if method.endswith("fp32") else "bfloat16"), model
    backend = "torch" if method.startswith("cached_torch") else "native"
    compute = method.endswith("_compute")
    name = method.removesuffix("_compute").rsplit("_", 1)[1]
    weights = {"fp32": "float32", "bf16": "bfloat16", "int8": "int8"}[name]
    extra = {"threads": pinned()} if backend == "native" else {}
    if compute:
        extra["compute"] = weights          # bf16 / int8 activations too (VDPBF16PS, VNNI, AMX)
    return mode.compile_cached(model, backend=backend, weights=weights, **extra), model


def onnx_step_and_chunk(model: mode.MoDE, cond: dict, noise: torch.Tensor, sigma: float):
    """The step and chunk closures of an onnxruntime session on model's export."""
    import numpy as np

    from mode.inference import onnx_loop
    folder = mode.export_onnx(model, Path(tempfile.mkdtemp(prefix="mode-bench-onnx-")) / "m")
    _, session = onnx_loop.load(folder, pinned())
    feeds = {k: v.numpy() for k, v in cond.items()}
    x = (noise * sigma).numpy()

    def one_step():
        return session.run(["denoised"], {**feeds, "x": x, "step": np.array(STEP, np.int64)})

    def chunk():
        return torch.from_numpy(mode.onnx_sample(folder, feeds, noise.numpy(), pinned()))
    return one_step, chunk


def pinned() -> int:
    """The native kernels run on torch's count throughout: the bench measures the kernels, not
    the thread governor's reaction to whatever else runs on the machine."""
    return torch.get_num_threads()


def measure(preset: str, batch: int, method: str, args, peaks: dict) -> dict:
    """One method on one case, in its own process (so memory and peak RSS are its own)."""
    cfg, model, cond, noise = setup(preset, batch)
    size = batch * cfg.n_tokens * mode.count_parameters(model)["active"]
    chunk_ok = size <= args.chunk_limit and (
        not method.startswith("compiled_") or batch <= args.compile_chunk_batch)
    dense = {w: dense_twin(cfg, w).eval() for w in ("active", "total")
             if method.startswith(f"dense_{w}")}
    sigma_step = float(get_sigmas("exponential", 10)[STEP])
    t0 = time.perf_counter()
    fast, net = build(method, model, dense)
    row = {"preset": preset, "batch": batch, "method": method,
           "build_s": time.perf_counter() - t0}
    if method == "onnxruntime_fp32":
        step, chunk = onnx_step_and_chunk(model, cond, noise, sigma_step)
    else:
        step, chunk = step_and_chunk(net, fast, cond, noise, STEP, sigma_step)
    row["step"] = timed(step, args.repeats, args.budget)
    if chunk_ok:
        row["chunk"] = timed(chunk, max(3, args.repeats // 2), args.budget)
        if not method.startswith("dense_") and method != "uncached_eager":
            row["max_abs_err_vs_uncached"] = float((chunk() - mode.sample(model, cond, noise))
                                                   .abs().max())
    a = analytic(net.cfg, batch)
    bytes_per = 2 if "bf16" in method else 1 if "int8" in method else 4
    t_step = row["step"]["median_s"]
    peak = peaks["gemm_bf16_GFLOPs" if "bf16" in method and "native" not in method
                 else "gemm_fp32_GFLOPs"]
    row.update(flops_per_forward=a["flops"], weight_bytes_per_forward=a["weight_params"] * bytes_per,
               GFLOPs=a["flops"] / t_step / 1e9, GBps=a["weight_params"] * bytes_per / t_step / 1e9,
               fraction_of_gemm_peak=a["flops"] / t_step / 1e9 / peak,
               fraction_of_read_bw=a["weight_params"] * bytes_per / t_step / 1e9 / peaks["read_GBps"])
    if fast is not None and getattr(fast, "nbytes", 0):
        row["compiled_bytes"] = fast.nbytes
    row["rss_mb"], row["peak_rss_mb"] = memory_mb()
    return row


def run_case(preset: str, batch: int, methods: list[str], args, peaks: dict) -> list[dict]:
    cfg = mode.MoDEConfig.preset(preset)
    size = batch * cfg.n_tokens * mode.count_parameters(mode.MoDE(cfg))["active"]
    if size > args.step_limit:
        print(f"{preset} B={batch}: skipped (tokens x active params {size:.2g} > --step-limit)")
        return [{"preset": preset, "batch": batch, "skipped": "over --step-limit"}]
    rows = []
    for method in methods:
        skip = None
        if method.startswith("compiled_") and batch > args.compile_max_batch:
            skip = f"torch.compile only up to batch {args.compile_max_batch}"
        elif method in ("compiled_bf16", "cached_torch_bf16") and \
                analytic(cfg, batch)["flops"] > args.torch_bf16_max_flops:
            skip = (f"torch bf16 GEMM measured {peaks['gemm_bf16_GFLOPs']:.1f} GFLOP/s here: "
                    "over --torch-bf16-max-flops")
        if skip:
            rows.append({"preset": preset, "batch": batch, "method": method, "skipped": skip})
            print(f"{preset:5s} B={batch:<4d} {method:20s} skipped ({skip})", flush=True)
            continue
        cmd = [sys.executable, __file__, "--worker", f"{preset},{batch},{method}",
               "--peaks", json.dumps(peaks)] + [f"--{k.replace('_', '-')}={v}" for k, v in (
                   ("repeats", args.repeats), ("budget", args.budget),
                   ("chunk_limit", args.chunk_limit), ("compile_chunk_batch",
                                                       args.compile_chunk_batch))]
        proc = subprocess.run(cmd, capture_output=True, text=True)
        if proc.returncode != 0:
            tail = (proc.stderr or proc.stdout).strip().splitlines()[-1:] or ["?"]
            row = {"preset": preset, "batch": batch, "method": method,
                   "failed": f"exit {proc.returncode}: {tail[0]}"}
            print(f"{preset:5s} B={batch:<4d} {method:20s} FAILED {row['failed']}", flush=True)
        else:
            row = json.loads(proc.stdout.strip().splitlines()[-1])
            chunk_txt = f"{row['chunk']['median_s'] * 1e3:9.1f} ms/chunk" if "chunk" in row \
                else " " * 18
            print(f"{preset:5s} B={batch:<4d} {method:20s} {row['step']['median_s'] * 1e3:9.2f} "
                  f"ms/step {chunk_txt} {row['GFLOPs']:6.1f} GFLOP/s  peak RSS "
                  f"{row['peak_rss_mb']:.0f} MB", flush=True)
        rows.append(row)
    return rows


def ratios(rows: list[dict]) -> list[dict]:
    """The issue's target ratios, for every (preset, batch) measured."""
    out = []
    pairs = [("native_bf16", "compiled_bf16"), ("native_bf16", "cached_torch_fp32"),
             ("native_fp32", "compiled_fp32"), ("native_fp32", "cached_torch_fp32"),
             ("native_fp32", "uncached_eager"), ("native_bf16", "native_fp32"),
             ("native_fp32", "dense_active_native"), ("native_fp32", "dense_total_native"),
             ("native_int8", "compiled_bf16"), ("native_int8", "native_fp32"),
             ("native_bf16_compute", "compiled_bf16"), ("native_int8_compute", "compiled_bf16"),
             ("native_int8_compute", "native_fp32"), ("native_bf16_compute", "native_fp32"),
             ("onnxruntime_fp32", "native_fp32"), ("onnxruntime_fp32", "compiled_fp32"),
             ("onnxruntime_fp32", "compiled_bf16"), ("fused_torch_fp32", "cached_torch_fp32"),
             ("cached_torch_fp32", "uncached_eager"), ("fused_torch_fp32", "uncached_eager")]
    keyed = {(r["preset"], r["batch"], r["method"]): r for r in rows if "step" in r}
    rows = [r for r in rows if "method" in r]
    for preset, batch in sorted({(r["preset"], r["batch"]) for r in rows}):
        for fast, base in pairs:
            f, b = keyed.get((preset, batch, fast)), keyed.get((preset, batch, base))
            if not f or not b:
                continue
            entry = {"preset": preset, "batch": batch, "method": fast, "vs": base,
                     "speedup_step": b["step"]["median_s"] / f["step"]["median_s"]}
            if "chunk" in f and "chunk" in b:
                entry["speedup_chunk"] = b["chunk"]["median_s"] / f["chunk"]["median_s"]
            out.append(entry)
    return out


def plot(rows: list[dict], out: Path) -> list[str]:
    """<out stem>_<preset>.png beside `out` (results/inference_<preset>.png for the default
    output): runs written to other files keep their own plots."""
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print("matplotlib not installed: no plots (pip install matplotlib)")
        return []
    files = []
    for preset in sorted({r["preset"] for r in rows}):
        fig, ax = plt.subplots(figsize=(7, 4.5))
        colors = plt.cm.tab20.colors
        for i, method in enumerate(METHODS):
            pts = sorted((r["flops_per_forward"] / 1e9, r["step"]["median_s"] * 1e3) for r in rows
                         if r.get("preset") == preset and r.get("method") == method and "step" in r)
            if pts:
                ax.plot(*zip(*pts), marker="osD^v<>"[i % 7], color=colors[(2 * i) % 20 + (i >= 10)],
                        label=method)
        ax.set(xscale="log", yscale="log", xlabel="GFLOPs per forward (batch 1, 8, 64, 512)",
               ylabel="ms per forward (one denoising step)", title=f"MoDE inference, {preset} preset")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=7)
        path = out.with_name(f"{out.stem}_{preset}.png")
        fig.tight_layout()
        fig.savefig(path, dpi=120)
        plt.close(fig)
        files.append(str(path))
    return files


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--presets", default="small,paper")
    p.add_argument("--batches", default="1,8,64,512")
    p.add_argument("--methods", default=",".join(METHODS))
    p.add_argument("--repeats", type=int, default=7)
    p.add_argument("--budget", type=float, default=20.0, help="seconds per timing before stopping early")
    p.add_argument("--chunk-limit", type=float, default=1e10,
                   help="time full chunks only where tokens x active params <= this")
    p.add_argument("--step-limit", type=float, default=2.5e11,
                   help="skip a (preset, batch) whose tokens x active params exceed this")
    p.add_argument("--compile-max-batch", type=int, default=8)
    p.add_argument("--torch-bf16-max-flops", type=float, default=6e10,
                   help="skip the PyTorch bf16 baselines above this many FLOPs per forward")
    p.add_argument("--compile-chunk-batch", type=int, default=1)
    p.add_argument("--out", default=str(Path(__file__).parent / "results" / "inference.json"))
    p.add_argument("--flops-only", action="store_true", help="only the FLOP-count cross-check")
    p.add_argument("--worker", help=argparse.SUPPRESS)
    p.add_argument("--peaks", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.worker:
        preset, batch, method = args.worker.split(",")
        print(json.dumps(measure(preset, int(batch), method, args, json.loads(args.peaks))))
        return 0
    if args.flops_only:
        print(json.dumps([flops_check(preset) for preset in args.presets.split(",")], indent=2))
        return 0
    methods = args.methods.split(",")
    unknown = sorted(set(methods) - set(METHODS))
    if unknown:
        p.error(f"unknown methods {unknown}; choose from {METHODS}")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    peaks = machine_peaks()
    print(json.dumps(peaks), flush=True)
    rows = []
    for preset in args.presets.split(","):
        for batch in (int(b) for b in args.batches.split(",")):
            rows += run_case(preset, batch, methods, args, peaks)
    result = {"machine": {"python": sys.version.split()[0], "torch": torch.__version__,
                          "threads": torch.get_num_threads(), "cpu": cpu_info(),
                          "build": mode.build_info(), "kernel_isa": mode.inference.native.kernel_isa(),
                          **peaks},
              "args": vars(args), "rows": rows, "ratios": ratios(rows),
              "flops_check": [flops_check(preset) for preset in args.presets.split(",")],
              "paper_claim": paper_claim(rows, args.presets.split(","))}
    result["plots"] = plot(rows, out)
    out.write_text(json.dumps(result, indent=2))
    for r in result["ratios"]:
        chunk = f"  chunk x{r['speedup_chunk']:.2f}" if "speedup_chunk" in r else ""
        print(f"{r['preset']:5s} B={r['batch']:<4d} {r['method']} vs {r['vs']}: "
              f"step x{r['speedup_step']:.2f}{chunk}")
    for r in result["paper_claim"]:
        speed = ", ".join(f"{k.removeprefix('speedup_')} x{v:.2f}" for k, v in r.items()
                          if k.startswith("speedup_") and not k.endswith("_timing"))
        print(f"{r['preset']:5s} B={r['batch']:<4d} caching: FLOPs -{r['flop_saving']:.0%} "
              f"(paper: over 80%), speed-up over uncached {speed or '-'} (paper: 2x)")
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
