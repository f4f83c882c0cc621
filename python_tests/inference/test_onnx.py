"""export_onnx -> onnxruntime equals compile_cached fp32 for every cacheable MoDE variant and for
policies; the exported loop runs without torch; refusals and bad inputs are clear errors."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest
import torch

pytest.importorskip("onnx")
pytest.importorskip("onnxruntime")

import mode  # noqa: E402
from conftest import random_cond, tiny_config  # noqa: E402
from policy_fixtures import TASKS, make_file, tiny_policy  # noqa: E402
from test_compile import VARIANTS, trained_like  # noqa: E402


def numpy_cond(cond):
    return {k: v.numpy() for k, v in cond.items()}


@pytest.mark.parametrize("overrides", VARIANTS,
                         ids=lambda d: ",".join(f"{k}={v}" for k, v in d.items()) or "mode")
def test_onnxruntime_equals_compile_cached(overrides, tmp_path, precision="float32"):
    cfg = tiny_config(n_layers=3, **overrides)
    model = trained_like(mode.MoDE(cfg))
    for schedule, steps in (("exponential", 10), ("karras", 4)):
        folder = mode.export_onnx(model, tmp_path / "export", steps=steps, schedule=schedule)
        fast = mode.compile_cached(model, steps=steps, schedule=schedule, precision="float32")
        for batch in (1, 3):                          # one graph for every batch size
            cond = random_cond(cfg, batch)
            noise = torch.randn(batch, cfg.action_horizon, cfg.action_dim)
            got = mode.onnx_sample(folder, numpy_cond(cond), noise.numpy())
            assert got.dtype == np.float32 and got.shape == tuple(noise.shape)
            assert np.abs(got - fast.sample(cond, noise).numpy()).max() <= 1e-4
    meta = json.loads((folder / "mode_onnx.json").read_text())
    assert meta["schedule"] == {"name": "karras", "steps": 4, "sigma_min": 1e-3,
                                "sigma_max": 80.0} and len(meta["sigmas"]) == 5


def test_only_routed_experts_are_in_the_graph_and_weights_are_stored_once(tmp_path):
    import onnx
    cfg = tiny_config(n_layers=2)
    model = trained_like(mode.MoDE(cfg))
    folder = mode.export_onnx(model, tmp_path / "export")
    graph = onnx.load(str(folder / "denoiser.onnx"), load_external_data=False).graph
    table = mode.compile_cached(model, precision="float32").table
    for l in range(cfg.n_layers):
        routed = {int(e) for e in table.ids[:, l].flatten()}
        ifs = [n for n in graph.node if n.op_type == "If" and
               any(a.g.name.startswith(f"l{l}_expert") for a in n.attribute)]
        assert len(ifs) == len(routed)               # one conditional expert per routed expert
    weights = sum(p.numel() for p in model.parameters()) * 4
    assert os.path.getsize(folder / "denoiser.onnx.data") < 1.5 * weights


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    path = make_file(tmp_path_factory.mktemp("data") / "demos.hdf5", n_per_task=4)
    return mode.DemoDataset(path, ["state"], chunk=5)


def test_policy_export_takes_observations_as_simulators_give_them(dataset, tmp_path):
    policy = tiny_policy(dataset).eval()
    folder = mode.export_onnx(policy, tmp_path / "policy")
    fast = mode.compile_cached(policy, precision="float32")
    state = np.random.default_rng(0).normal(size=6)               # float64, unbatched
    noise = torch.randn(5, 3)
    got = mode.onnx_sample(folder, {"observation.state": state, "task": TASKS[2]}, noise.numpy())
    ref = fast.predict_action_chunk({"observation.state": state, "task": TASKS[2]},
                                    noise=noise[None])
    assert got.shape == (5, 3) and np.abs(got - ref.numpy()).max() <= 1e-4
    batch = {"observation.state": np.stack([state, -state]), "task": [TASKS[0], TASKS[1]]}
    noise2 = torch.randn(2, 5, 3)
    assert np.abs(mode.onnx_sample(folder, batch, noise2.numpy())
                  - fast.predict_action_chunk(batch, noise=noise2).numpy()).max() <= 1e-4
    with pytest.raises(ValueError, match="task 'fly away': not among the 3 instructions"):
        mode.onnx_sample(folder, {"observation.state": state, "task": "fly away"}, noise.numpy())
    with pytest.raises(ValueError, match=r"observation.state: contains NaN or inf at batch "
                                         r"index \[1\]"):
        mode.onnx_sample(folder, {**batch, "observation.state": np.stack([state, state * np.nan])},
                         noise2.numpy())


@pytest.mark.parametrize("state_norm", ["mean_std", "min_max"])
def test_goal_state_policy_export(tmp_path, state_norm):
    path = make_file(tmp_path / "demos.hdf5", n_per_task=3)
    ds = mode.DemoDataset(path, ["state"], chunk=5, goal_key="state")
    policy = tiny_policy(ds, goal="state", state_norm=state_norm).eval()
    folder = mode.export_onnx(policy, tmp_path / "policy")
    obs = {"observation.state": np.ones(6, np.float32), "observation.goal": np.zeros(6)}
    noise = torch.randn(1, 5, 3)
    ref = mode.compile_cached(policy, precision="float32").predict_action_chunk(obs, noise=noise)
    assert np.abs(mode.onnx_sample(folder, obs, noise.numpy()) - ref.numpy()).max() <= 1e-4


def test_the_exported_loop_runs_without_torch(dataset, tmp_path):
    policy = tiny_policy(dataset).eval()
    folder = mode.export_onnx(policy, tmp_path / "policy")
    state, noise = np.linspace(-1, 1, 6), np.random.default_rng(1).normal(size=(5, 3))
    np.save(tmp_path / "noise.npy", noise)
    script = (f"import sys; sys.modules['torch'] = None; sys.modules['mode'] = None\n"
              f"sys.path.insert(0, {str(folder)!r})\n"
              "import numpy as np\nfrom sample import onnx_sample\n"
              f"a = onnx_sample({str(folder)!r}, {{'observation.state': np.linspace(-1, 1, 6), "
              f"'task': {TASKS[0]!r}}}, np.load({str(tmp_path / 'noise.npy')!r}))\n"
              f"np.save({str(tmp_path / 'out.npy')!r}, a)\n")
    subprocess.run([sys.executable, "-c", script], check=True, cwd=tmp_path)
    ref = mode.onnx_sample(folder, {"observation.state": state, "task": TASKS[0]}, noise)
    np.testing.assert_array_equal(np.load(tmp_path / "out.npy"), ref)


def test_refusals_and_bad_inputs(dataset, tmp_path):
    with pytest.raises(mode.NotCacheableError):
        mode.export_onnx(mode.MoDE(tiny_config(routing="token")).eval(), tmp_path / "t")
    image_policy = tiny_policy(dataset, cameras=["corner"], image_size=32, resnet_depth=18)
    with pytest.raises(ValueError, match="cameras"):
        mode.export_onnx(image_policy, tmp_path / "img")
    with pytest.raises(ValueError, match="expected a MoDE model or a MoDEPolicy"):
        mode.export_onnx(torch.nn.Linear(2, 2), tmp_path / "lin")
    cfg = tiny_config()
    folder = mode.export_onnx(mode.MoDE(cfg).eval(), tmp_path / "m")
    cond = numpy_cond(random_cond(cfg, 2))
    noise = np.zeros((2, cfg.action_horizon, cfg.action_dim), np.float32)
    bad = dict(cond, goal=cond["goal"].copy())
    bad["goal"][1, 0] = np.inf
    with pytest.raises(ValueError, match=r"goal: contains NaN or inf at batch index \[1\]"):
        mode.onnx_sample(folder, bad, noise)
    with pytest.raises(ValueError, match="noise: expected finite"):
        mode.onnx_sample(folder, cond, noise[:, :2])
    with pytest.raises(ValueError, match="not a mode.export_onnx folder"):
        mode.onnx_sample(tmp_path, cond, noise)
    with pytest.raises(ValueError, match="'goal' and 'obs'"):
        mode.onnx_sample(folder, {"observation.state": np.zeros(6)}, noise)


def test_reexport_replaces_whole_exports_and_a_failed_one_loses_nothing(tmp_path, monkeypatch):
    import onnx
    cfg = tiny_config()
    a, b = trained_like(mode.MoDE(cfg), seed=1), trained_like(mode.MoDE(cfg), seed=2)
    cond, noise = random_cond(cfg, 2), torch.randn(2, cfg.action_horizon, cfg.action_dim)
    folder = tmp_path / "export"
    mode.export_onnx(a, folder)
    first = mode.onnx_sample(folder, numpy_cond(cond), noise.numpy())
    mode.export_onnx(b, folder)                      # the new weights, not a cached session
    second = mode.onnx_sample(folder, numpy_cond(cond), noise.numpy())
    assert np.abs(second - mode.compile_cached(b, precision="float32").sample(cond, noise).numpy()).max() <= 1e-4
    assert np.abs(first - second).max() > 1e-3

    def disk_full(*args, **kwargs):
        raise OSError("No space left on device")
    monkeypatch.setattr(onnx, "save_model", disk_full)
    with pytest.raises(OSError, match="No space"):
        mode.export_onnx(a, folder)
    assert sorted(os.listdir(tmp_path)) == ["export"]
    np.testing.assert_array_equal(mode.onnx_sample(folder, numpy_cond(cond), noise.numpy()),
                                  second)
