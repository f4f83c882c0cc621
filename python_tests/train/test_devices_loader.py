"""Where and how a run trains: device selection (clear errors, nothing written), DataLoader
workers that change nothing, gradient clipping, checkpoint retention, resume that keeps the
run's own configuration; CUDA checks where a GPU is present."""

import json

import pytest
import torch

import mode
from mode.cli import main
from mode.train import Trainer, TrainConfig, clip_gradients, prepare_run, resolve_device
from mode.train.setup import resume_settings
from policy_fixtures import make_file, tiny_policy

NO_CUDA = not torch.cuda.is_available()


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return make_file(tmp_path_factory.mktemp("data") / "demos.hdf5", n_per_task=6)


@pytest.fixture(scope="module")
def dataset(data):
    return mode.DemoDataset(data, ["state"], chunk=5)


def quick(**kw):
    base = dict(steps=12, batch_size=16, lr=1e-3, ckpt_every=6, log_every=5, progress=False,
                seed=3)
    return TrainConfig(**{**base, **kw})


def test_device_names_and_missing_devices():
    assert resolve_device("cpu") == torch.device("cpu")
    with pytest.raises(ValueError, match="TrainConfig.device='gpu'"):
        TrainConfig(device="gpu")
    if NO_CUDA:
        assert resolve_device("auto").type in ("cpu", "mps")
        with pytest.raises(ValueError, match="CUDA is not available"):
            resolve_device("cuda:0")


@pytest.mark.skipif(not NO_CUDA, reason="this machine has CUDA")
def test_asking_for_cuda_without_it_fails_before_anything_is_written(data, dataset, tmp_path):
    with pytest.raises(ValueError, match="device='cuda': CUDA is not available"):
        prepare_run(data, tmp_path / "run", overrides={"device": "cuda"})
    assert not (tmp_path / "run").exists()
    with pytest.raises(ValueError, match="CUDA is not available"):
        Trainer(tiny_policy(dataset), dataset, quick(device="cuda"), tmp_path / "t")
    assert not (tmp_path / "t").exists()
    with pytest.raises(ValueError, match="fp16 autocast .* CUDA"):
        Trainer(tiny_policy(dataset), dataset, quick(device="cpu", fp16=True), tmp_path / "t")


def weights(out):
    return mode.MoDEPolicy.from_pretrained(out / "policy").state_dict()


def test_loader_workers_change_nothing_and_resume_exactly(dataset, tmp_path):
    runs = {}
    for name, workers in (("w0", 0), ("w2", 2)):
        torch.manual_seed(0)
        trainer = Trainer(tiny_policy(dataset), dataset, quick(num_workers=workers),
                          tmp_path / name)
        runs[name] = trainer.fit()
        assert trainer.device == torch.device("cpu")
    assert [r["loss"] for r in runs["w0"]] == [r["loss"] for r in runs["w2"]]   # bit-identical
    a, b = weights(tmp_path / "w0"), weights(tmp_path / "w2")
    assert all(torch.equal(a[k], b[k]) for k in a)
    # Interrupted at step 6 and resumed, with workers both times: the uninterrupted run.
    torch.manual_seed(0)
    Trainer(tiny_policy(dataset), dataset, quick(num_workers=2), tmp_path / "cut").fit(stop_at=6)
    torch.manual_seed(99)
    resumed = Trainer(tiny_policy(dataset), dataset, quick(num_workers=2),
                      tmp_path / "cut").fit(resume=True)
    assert [r["loss"] for r in resumed] == pytest.approx([r["loss"] for r in runs["w0"]],
                                                         rel=1e-5, abs=1e-7)
    assert all(r["grad_norm"] > 0 for r in resumed)


def test_clip_gradients_by_hand():
    a, b = torch.zeros(2, requires_grad=True), torch.zeros(2, requires_grad=True)
    unused = torch.zeros(3, requires_grad=True)                    # no gradient: ignored
    a.grad, b.grad = torch.tensor([3.0, 4.0]), torch.tensor([0.0, 12.0])   # norm 13
    assert clip_gradients([a, b, unused], 0.0) == pytest.approx(13.0)
    assert torch.equal(a.grad, torch.tensor([3.0, 4.0]))           # 0: untouched
    assert clip_gradients([a, b, unused], 6.5) == pytest.approx(13.0)
    torch.testing.assert_close(a.grad, torch.tensor([1.5, 2.0]), rtol=1e-5, atol=0)
    torch.testing.assert_close(b.grad, torch.tensor([0.0, 6.0]), rtol=1e-5, atol=0)
    assert clip_gradients([a, b], 100.0) == pytest.approx(6.5)     # under the limit: kept
    torch.testing.assert_close(b.grad, torch.tensor([0.0, 6.0]), rtol=1e-5, atol=0)


def test_the_optimizer_sees_clipped_gradients(dataset, tmp_path):
    trainer = Trainer(tiny_policy(dataset), dataset, quick(steps=3, grad_clip=0.01),
                      tmp_path / "clip")
    seen = []
    step = trainer.opt.step

    def spy(*args, **kwargs):
        grads = [p.grad for g in trainer.opt.param_groups for p in g["params"]
                 if p.grad is not None]
        seen.append(float(torch.nn.utils.get_total_norm(grads)))
        return step(*args, **kwargs)
    trainer.opt.step = spy
    history = trainer.fit()
    assert all(r["grad_norm"] > 0.01 for r in history)              # logged before clipping
    assert seen == pytest.approx([0.01] * 3, rel=1e-4)


def test_keep_last_checkpoints(dataset, tmp_path):
    for keep, expect in ((2, ["step_00000009", "step_00000012"]),
                         (0, ["step_00000003", "step_00000006", "step_00000009",
                              "step_00000012"])):
        out = tmp_path / f"keep{keep}"
        Trainer(tiny_policy(dataset), dataset, quick(ckpt_every=3, keep_last=keep), out).fit()
        kept = sorted(p.name for p in (out / "checkpoints").glob("step_*"))
        assert kept == expect
        assert (out / "checkpoints" / "latest").read_text().strip() == "step_00000012"


TINY = {"embed_dim": 32, "n_layers": 2, "n_heads": 4, "task_dim": 16, "batch_size": 16,
        "progress": False}


def test_resume_restores_the_saved_configuration(data, tmp_path):
    out = tmp_path / "run"
    first = prepare_run(data, out, chunk=5, overrides={**TINY, "steps": 30, "lr": 3e-4})
    saved = json.loads((out / "resolved_config.json").read_text())
    # Nothing on the command line: every field comes back (steps 30, not the default 2000).
    settings = resume_settings(out, [data], {}, {})
    assert settings["changed"] == []
    again = prepare_run([data], out, **{k: v for k, v in settings.items() if k not in
                                        ("changed", "saved_policy")})
    assert again.resolved["train"] == saved["train"] and again.train_config.steps == 30
    assert settings["saved_policy"] == saved["policy"]
    assert again.resolved["policy"] == first.resolved["policy"]
    with pytest.raises(ValueError, match=r"train.steps \(saved 30, command line 40\).*"
                                         r"--change-config"):
        resume_settings(out, [data], {"steps": 40}, {})
    changed = resume_settings(out, [data], {"steps": 40}, {}, allow_changes=True)
    assert changed["overrides"]["train.steps"] == 40 and "train.steps" in changed["changed"][0]
    with pytest.raises(ValueError, match=r"model.embed_dim \(saved 32, command line 64\)"):
        resume_settings(out, [data], {"embed_dim": 64}, {}, allow_changes=True)
    with pytest.raises(ValueError, match=r"chunk \(saved 5, command line 8\)"):
        resume_settings(out, [data], {}, {"chunk": 8})
    with pytest.raises(ValueError, match="data"):
        resume_settings(out, [str(tmp_path / "other.hdf5")], {}, {})
    assert resume_settings(tmp_path / "empty", [data], {}, {}) is None


def test_cli_resume_device_and_validation(data, tmp_path, capsys):
    out = tmp_path / "cli"
    base = ["train", "--data", data, "--out", str(out), "--chunk", "5", "--device", "cpu"]
    knobs = [f"{k}={json.dumps(v)}" for k, v in TINY.items()]
    assert main([*base, "--val-data", data, "--val-every", "2", "steps=4", "ckpt_every=2",
                 "val_windows=16", *knobs]) == 0
    assert "on cpu" in capsys.readouterr().out
    history = json.loads((out / "history.json").read_text())
    assert [r["step"] for r in history if "val_action_mse" in r] == [2, 4]
    assert all("grad_norm" in r for r in history)
    # --resume with nothing else: the saved run (4 steps, done); a different steps= is refused.
    assert main(["train", "--data", data, "--out", str(out), "--resume"]) == 0
    with pytest.raises(SystemExit, match=r"train.steps \(saved 4, command line 6\)"):
        main(["train", "--data", data, "--out", str(out), "--resume", "steps=6"])
    assert main(["train", "--data", data, "--out", str(out), "--resume", "--change-config",
                 "steps=6"]) == 0
    assert json.loads((out / "train_config.json").read_text())["steps"] == 6
    with pytest.raises(SystemExit, match="need --val-every"):
        main([*base, "--val-data", data, "steps=2", *knobs])


@pytest.mark.skipif(NO_CUDA, reason="needs a CUDA GPU")
def test_cuda_training_with_bf16_autocast_ema_and_a_round_trip(dataset, tmp_path):
    torch.manual_seed(0)
    trainer = Trainer(tiny_policy(dataset), dataset,
                      quick(steps=20, device="cuda", bf16=True, num_workers=2), tmp_path / "gpu")
    history = trainer.fit()
    assert trainer.device.type == "cuda" and len(history) == 20
    assert next(trainer.policy.parameters()).is_cuda
    assert all(v.is_cuda for v in trainer.ema.shadow.values())
    loaded = mode.MoDEPolicy.from_pretrained(tmp_path / "gpu" / "policy")
    for k, v in loaded.state_dict().items():
        torch.testing.assert_close(v, trainer.ema.shadow[k].cpu())
    batch = {"observation.state": torch.zeros(6), "task": loaded.config.task_vocab[0]}
    assert loaded.to("cuda").predict_action_chunk(batch).shape == (5, 3)
