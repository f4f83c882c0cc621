"""Data-parallel training: 2 CPU processes under torchrun (gloo) equal 1 process at the same
global batch: the same per-step losses and the same final weights, within float tolerance."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys

import pytest
import torch
from safetensors.torch import load_file

from mode.utils.draws import BatchDraws
from policy_fixtures import make_file


def test_shards_of_a_draw_are_the_rows_of_the_whole_draw():
    whole = BatchDraws(torch.Generator().manual_seed(5), 6).randn(6, 3)
    parts = [BatchDraws(torch.Generator().manual_seed(5), 6, lo, lo + 3).randn(3, 3)
             for lo in (0, 3)]
    assert torch.equal(torch.cat(parts), whole)
    with pytest.raises(ValueError, match="shard has 3"):
        BatchDraws(None, 6, 0, 3).rand(4)


@pytest.mark.parametrize("device", [
    "cpu",
    pytest.param("cuda", marks=pytest.mark.skipif(
        torch.cuda.device_count() < 2, reason="NCCL DDP needs two CUDA GPUs (one per process)"))])
def test_two_process_ddp_matches_one_process(tmp_path, device):
    # On CUDA: NCCL, each process's module on its own GPU before DDP wraps it.
    torchrun = shutil.which("torchrun") or os.path.join(os.path.dirname(sys.executable),
                                                        "torchrun")
    mode_cli = shutil.which("mode") or os.path.join(os.path.dirname(sys.executable), "mode")
    data = make_file(tmp_path / "demos.hdf5", n_per_task=4)
    args = ["train", "--data", data, "--chunk", "5", "steps=6", "batch_size=16", "lr=1e-3",
            "embed_dim=32", "n_layers=2", "n_heads=4", "attn_dropout=0", "resid_dropout=0",
            "mlp_dropout=0", "task_dim=16", "progress=false", "ckpt_every=6", "shift_pad=0",
            "--device", "auto" if device == "cuda" else "cpu"]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    runs = {"one": [mode_cli, *args, "--out", str(tmp_path / "one")],
            "two": [torchrun, "--standalone", "--nproc_per_node=2", mode_cli, *args,
                    "--out", str(tmp_path / "two")]}
    for name, cmd in runs.items():
        proc = subprocess.run(cmd, cwd=tmp_path, env=env, capture_output=True, text=True,
                              timeout=600)
        assert proc.returncode == 0, (name, proc.stderr[-3000:])
    for name, world in (("one", 1), ("two", 2)):
        assert json.loads((tmp_path / name / "train_config.json").read_text())["world_size"] == world
    h1 = json.loads((tmp_path / "one" / "history.json").read_text())
    h2 = json.loads((tmp_path / "two" / "history.json").read_text())
    assert len(h1) == len(h2) == 6
    for a, b in zip(h1, h2):
        assert b["loss"] == pytest.approx(a["loss"], rel=1e-4, abs=1e-6)
        assert b["lb_loss"] == pytest.approx(a["lb_loss"], rel=1e-4, abs=1e-6)
    w1 = load_file(str(tmp_path / "one" / "policy" / "model.safetensors"))
    w2 = load_file(str(tmp_path / "two" / "policy" / "model.safetensors"))
    assert set(w1) == set(w2)
    for k in w1:
        torch.testing.assert_close(w2[k], w1[k], rtol=1e-4, atol=1e-5, msg=k)
    assert h1[0]["loss"] != h1[-1]["loss"]          # it did train
