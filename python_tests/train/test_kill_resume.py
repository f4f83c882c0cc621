"""SIGKILL a real `mode train` process at a random step, resume it, and get the run that was
never interrupted: atomic checkpoints plus saved optimizer, RNG and data-order state."""

import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import torch
from safetensors.torch import load_file

from policy_fixtures import make_file

ARGS = ["steps=200", "ckpt_every=10", "batch_size=16", "lr=0.001", "progress=false",
        "embed_dim=32", "n_layers=2", "n_heads=4", "task_dim=16", "seed=5"]


def train_cmd(data, out, *extra):
    mode_cli = [sys.executable, "-c", "import sys, mode.cli; sys.exit(mode.cli.main())"]
    return mode_cli + ["train", "--data", str(data), "--out", str(out), "--chunk", "5",
                       *extra, *ARGS]


def latest_step(out: Path) -> int:
    pointer = out / "checkpoints" / "latest"
    try:
        return int(pointer.read_text().strip().split("_")[1])
    except (OSError, IndexError, ValueError):
        return 0


def test_sigkill_then_resume_equals_the_uninterrupted_run(tmp_path):
    data = make_file(tmp_path / "demos.hdf5", n_per_task=4)
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    # cwd=tmp_path: `python -c` puts the working directory first on sys.path, and the source
    # folder must not shadow the installed package.
    full = subprocess.run(train_cmd(data, tmp_path / "full"), env=env, capture_output=True,
                          text=True, timeout=600, cwd=tmp_path)
    assert full.returncode == 0, full.stderr[-2000:]

    kill_after = random.Random(os.getpid()).randrange(30, 150)
    proc = subprocess.Popen(train_cmd(data, tmp_path / "cut"), env=env, cwd=tmp_path,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 600
    while latest_step(tmp_path / "cut") < kill_after and proc.poll() is None:
        assert time.time() < deadline
        time.sleep(0.005)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    killed_at = latest_step(tmp_path / "cut")
    assert killed_at < 200, "training finished before it could be killed"

    resumed = subprocess.run(train_cmd(data, tmp_path / "cut", "--resume"), env=env,
                             capture_output=True, text=True, timeout=600, cwd=tmp_path)
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    a = load_file(str(tmp_path / "full" / "policy" / "model.safetensors"))
    b = load_file(str(tmp_path / "cut" / "policy" / "model.safetensors"))
    assert a.keys() == b.keys()
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=1e-5, atol=1e-6, msg=f"{k} (killed at {killed_at})")
    history_a = torch.load(tmp_path / "full" / "checkpoints" / "step_00000200" / "train_state.pt",
                           weights_only=True)["history"]
    history_b = torch.load(tmp_path / "cut" / "checkpoints" / "step_00000200" / "train_state.pt",
                           weights_only=True)["history"]
    assert [round(r["loss"], 5) for r in history_a] == [round(r["loss"], 5) for r in history_b]
