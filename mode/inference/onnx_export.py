"""Write the cached denoiser of one sampling schedule as an ONNX folder: denoiser.onnx (+ its
weights file), mode_onnx.json (schedule, sizes, sampler, a policy's normalisation) and sample.py,
the numpy + onnxruntime sampling loop (onnx_loop.py)."""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from pathlib import Path
from typing import Any

from ..diffusion import get_sigmas
from ..nn import MoDE
from ..utils.atomic import current_umask
from .onnx_graph import OPSET, DenoiserGraph
from .route_table import RouteTable, check_cacheable

FORMAT = "mode-onnx/1"
GRAPH = "denoiser.onnx"


def export_denoiser(model: MoDE, folder: str | Path, steps: int = 10,
                    schedule: str = "exponential", sigma_min: float = 1e-3,
                    sigma_max: float = 80.0, policy: dict[str, Any] | None = None) -> Path:
    """Export `model` (eval mode, noise-routed MoDE: what compile_cached accepts) for one
    schedule; `policy`: the encoder and normalisation description a policy adds (see
    mode.policy.onnx_export). Returns the folder."""
    try:
        import onnx
    except ImportError as err:
        raise ImportError("export_onnx needs the onnx package: pip install 'mode[onnx]'") from err
    check_cacheable(model)
    if next(model.parameters()).device.type != "cpu":
        raise ValueError("export_onnx: move the model to the CPU first (.cpu())")
    model = model.eval()
    sigmas = get_sigmas(schedule, steps, sigma_min, sigma_max)
    proto = DenoiserGraph(model, RouteTable.build(model, sigmas)).build()
    onnx.checker.check_model(proto)
    cfg = model.cfg
    meta = {"format": FORMAT, "graph": GRAPH, "opset": OPSET, "sampler": "ddim",
            "schedule": {"name": schedule, "steps": steps, "sigma_min": sigma_min,
                         "sigma_max": sigma_max},
            "sigmas": [float(s) for s in sigmas],
            "action_horizon": cfg.action_horizon, "action_dim": cfg.action_dim,
            "goal_dim": cfg.goal_dim, "obs_dim": cfg.obs_dim, "n_obs_tokens": cfg.n_obs_tokens,
            "policy": policy}
    # Written whole into a sibling folder, then swapped in: an interrupted export leaves the
    # previous one intact, never a graph beside another export's weights.
    folder = Path(folder)
    tmp = Path(tempfile.mkdtemp(prefix=folder.name + ".", dir=folder.parent.resolve()))
    try:
        # The weights go to one external file: a protobuf is limited to 2 GB.
        onnx.save_model(proto, str(tmp / GRAPH), save_as_external_data=True,
                        all_tensors_to_one_file=True, location=GRAPH + ".data",
                        size_threshold=1024)
        (tmp / "mode_onnx.json").write_text(json.dumps(meta, indent=1) + "\n")
        shutil.copyfile(Path(__file__).with_name("onnx_loop.py"), tmp / "sample.py")
        os.chmod(tmp, 0o777 & ~current_umask())
        old = folder.with_name(tmp.name + ".old")
        if folder.exists():
            os.replace(folder, old)
        os.replace(tmp, folder)
        shutil.rmtree(old, ignore_errors=True)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return folder
