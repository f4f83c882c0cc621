import math

import pytest
import torch

import mode
from mode.train import (EMA, Trainer, TrainConfig, action_mse, batches, freeze_routers, lr_factor,
                        param_groups)
from policy_fixtures import make_file, tiny_policy


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    path = make_file(tmp_path_factory.mktemp("data") / "demos.hdf5", n_per_task=6)
    return mode.DemoDataset(path, ["state"], chunk=5)


def quick(**kw):
    base = dict(steps=20, batch_size=16, lr=1e-3, ckpt_every=10, log_every=5, progress=False,
                seed=3)
    base.update(kw)
    return TrainConfig(**base)


def test_lr_schedule_shape():
    total = 1000
    f = [lr_factor(s, total, 0.02, 0.08) for s in range(total)]
    assert f[0] == pytest.approx(0.1) and f[19] < 1.0 and f[20] == 1.0 and f[99] == 1.0
    assert f[100] == pytest.approx(1.0) and f[550] == pytest.approx(0.5, abs=0.01)
    assert f[-1] < 1e-4
    assert all(a >= b for a, b in zip(f[100:], f[101:]))


def test_ema_decay_warm_up():
    ema = EMA(torch.nn.Linear(2, 2), max_decay=0.9999)
    assert ema.decay(0) == 0.0
    assert ema.decay(7) == pytest.approx(1 - 8 ** (-2 / 3))
    assert ema.decay(10**9) == 0.9999
    model = torch.nn.Linear(1, 1, bias=False)
    ema = EMA(model)
    with torch.no_grad():
        model.weight.fill_(2.0)
    ema.update(model, 0)                          # decay 0: copies the weights
    assert float(ema.shadow["weight"]) == 2.0
    # 0 < d < 1: shadow = d * old + (1 - d) * new, step by step (d = 1 - (1 + step)^(-2/3)).
    shadow = 2.0
    for step, value in ((3, 5.0), (10, -1.0), (50, 0.25)):
        with torch.no_grad():
            model.weight.fill_(value)
        ema.update(model, step)
        d = 1 - (1 + step) ** (-2 / 3)
        assert 0 < d < 1
        shadow = d * shadow + (1 - d) * value
        assert float(ema.shadow["weight"]) == pytest.approx(shadow, rel=1e-6)
    assert float(model.weight) == 0.25            # the model itself is untouched


def test_batches_are_deterministic_and_cover_each_epoch():
    a = [b for b, _ in zip(batches(10, 3, 0, 0, 0), range(6))]
    b = [b for b, _ in zip(batches(10, 3, 0, 0, 0), range(6))]
    assert a == b
    first_epoch = sorted(i for idx, e, _ in a[:3] for i in idx)
    assert len(set(first_epoch)) == 9
    resumed = next(batches(10, 3, 0, *a[3][1:]))
    assert resumed == a[4]
    with pytest.raises(ValueError, match="fewer than batch_size"):
        next(batches(2, 3, 0, 0, 0))


def test_resume_reproduces_the_uninterrupted_run(dataset, tmp_path):
    torch.manual_seed(0)
    full = Trainer(tiny_policy(dataset), dataset, quick(), tmp_path / "full").fit()
    torch.manual_seed(0)
    first = Trainer(tiny_policy(dataset), dataset, quick(), tmp_path / "split")
    first.fit(stop_at=10)
    torch.manual_seed(123)                        # a fresh process would not share RNG state
    second = Trainer(tiny_policy(dataset), dataset, quick(), tmp_path / "split")
    resumed = second.fit(resume=True)
    assert [r["step"] for r in resumed] == list(range(1, 21))
    for a, b in zip(full, resumed):
        assert a["loss"] == pytest.approx(b["loss"], rel=1e-5, abs=1e-7)
    ema_full = mode.MoDEPolicy.from_pretrained(tmp_path / "full" / "policy").state_dict()
    ema_split = mode.MoDEPolicy.from_pretrained(tmp_path / "split" / "policy").state_dict()
    for k in ema_full:
        torch.testing.assert_close(ema_full[k], ema_split[k], atol=1e-6, rtol=1e-5)


def test_interrupted_checkpoint_write_keeps_the_previous_one(dataset, tmp_path, monkeypatch):
    trainer = Trainer(tiny_policy(dataset), dataset, quick(), tmp_path / "run")
    trainer.fit(stop_at=10)
    good = trainer.latest_checkpoint()
    assert good.name == "step_00000010"
    real_save = torch.save

    def dying_save(*args, **kwargs):
        raise KeyboardInterrupt("killed while writing")

    monkeypatch.setattr(torch, "save", dying_save)
    with pytest.raises(KeyboardInterrupt):
        trainer.fit()                              # dies writing the step-20 checkpoint
    monkeypatch.setattr(torch, "save", real_save)
    assert trainer.latest_checkpoint() == good
    assert (tmp_path / "run" / "checkpoints" / "step_00000020.tmp").exists()
    mode.MoDEPolicy.from_pretrained(good)          # still loadable
    again = Trainer(tiny_policy(dataset), dataset, quick(), tmp_path / "run")
    history = again.fit(resume=True)
    assert history[-1]["step"] == 20 and again.latest_checkpoint().name == "step_00000020"


def test_full_disk_during_a_checkpoint_keeps_the_previous_one(dataset, tmp_path, monkeypatch):
    import errno

    import safetensors.torch
    trainer = Trainer(tiny_policy(dataset), dataset, quick(), tmp_path / "run")
    trainer.fit(stop_at=10)
    good = trainer.latest_checkpoint()
    real = safetensors.torch.save_file

    def disk_full(tensors, filename, metadata=None):
        with open(filename, "wb") as f:             # a partial file, then the disk is full
            f.write(b"\0" * 100)
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(safetensors.torch, "save_file", disk_full)
    with pytest.raises(OSError, match="step 20 not written.*No space left.*step_00000010 is "
                                      "still in force") as err:
        trainer.fit()
    assert err.value.errno == errno.ENOSPC
    monkeypatch.setattr(safetensors.torch, "save_file", real)
    assert trainer.latest_checkpoint() == good
    assert not (tmp_path / "run" / "checkpoints" / "step_00000020.tmp").exists()
    mode.MoDEPolicy.from_pretrained(good)
    again = Trainer(tiny_policy(dataset), dataset, quick(), tmp_path / "run")
    assert again.fit(resume=True)[-1]["step"] == 20


def test_training_learns_the_demonstrations(dataset, tmp_path):
    """Loss falls, and sampled chunks beat the best constant guess (the per-dimension mean)."""
    torch.manual_seed(0)
    policy = tiny_policy(dataset, steps=10)
    cfg = TrainConfig(steps=300, batch_size=64, lr=2e-3, weight_decay=0.0, ckpt_every=300,
                      progress=False, seed=0)
    history = Trainer(policy, dataset, cfg, tmp_path / "run").fit()
    first = sum(r["mse"] for r in history[:20]) / 20
    last = sum(r["mse"] for r in history[-20:]) / 20
    assert last < 0.5 * first
    trained = mode.MoDEPolicy.from_pretrained(tmp_path / "run" / "policy")
    acts = torch.cat([torch.as_tensor(a) for a in dataset.iter_arrays("actions")]).float()
    chance = float(((acts - acts.mean(0)) ** 2).mean())
    mse = action_mse(trained, dataset, n=256)
    assert mse < 0.5 * chance, (mse, chance)


def test_fine_tuning_freezes_routers(dataset, tmp_path):
    policy = tiny_policy(dataset)
    freeze_routers(policy)
    assert policy.model.cfg.lb_weight == 0.0
    router = policy.model.blocks[0].moe.router
    before = [p.clone() for p in router.parameters()]
    Trainer(policy, dataset, quick(steps=5, ckpt_every=5), tmp_path / "ft").fit()
    assert all(torch.equal(a, b) for a, b in zip(before, router.parameters()))
    policy.train()
    batch_obs = torch.zeros(4, 5, 3)
    c = torch.full((4,), -0.3)
    cond = {"goal": torch.randn(4, 32), "obs": torch.randn(4, 1, 6)}
    r1 = policy.model(batch_obs, c, cond).routing[0].ids
    r2 = policy.model(batch_obs, c, cond).routing[0].ids
    assert torch.equal(r1, r2)                     # deterministic routing in training


def test_train_config_validation():
    with pytest.raises(ValueError, match="TrainConfig.steps=0"):
        TrainConfig(steps=0)
    with pytest.raises(ValueError, match="TrainConfig.lr"):
        TrainConfig(lr=-1.0)
    assert math.isclose(TrainConfig().weight_decay, 0.05)
    with pytest.raises(ValueError, match="warmup_frac and hold_frac"):
        TrainConfig(warmup_frac=-0.5, hold_frac=0.6)      # the sum alone is in [0, 1]
    assert TrainConfig(lr=1).lr == 1.0 and isinstance(TrainConfig(lr=1).lr, float)


@pytest.mark.parametrize("overrides, field", [
    (dict(lr=float("inf")), "lr"),
    (dict(lr="1e-4"), "lr"),
    (dict(beta2=1.0), "beta2"),
    (dict(ema_max=float("nan")), "ema_max"),
    (dict(weight_decay=-0.1), "weight_decay"),
    (dict(batch_size=True), "batch_size"),
    (dict(seed=-1), "seed"),
    (dict(val_every=0.5), "val_every"),
])
def test_train_config_names_the_bad_field(overrides, field):
    with pytest.raises(ValueError, match=rf"TrainConfig\.{field}="):
        TrainConfig(**overrides)


def test_periodic_validation_and_rollout_hook(dataset, tmp_path):
    calls = []

    def hook(policy, step):
        assert not policy.training
        calls.append(step)
        return {"rollout_success": 0.5}

    cfg = quick(steps=10, val_every=5, val_windows=16)
    history = Trainer(tiny_policy(dataset), dataset, cfg, tmp_path / "v", val_dataset=dataset,
                      rollout_hook=hook).fit()
    assert calls == [5, 10]
    assert "val_action_mse" in history[4] and history[4]["rollout_success"] == 0.5
    assert "val_action_mse" not in history[3]


def test_tensorboard_logging_or_a_clear_hint(dataset, tmp_path):
    try:
        import tensorboard  # noqa: F401
    except ImportError:
        with pytest.raises(ImportError, match="pip install tensorboard"):
            Trainer(tiny_policy(dataset), dataset, quick(tensorboard=True), tmp_path / "run")
        return
    trainer = Trainer(tiny_policy(dataset), dataset, quick(steps=10, tensorboard=True),
                      tmp_path / "run")
    trainer.fit()
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
    events = EventAccumulator(str(tmp_path / "run" / "tensorboard"))
    events.Reload()
    losses = events.Scalars("train/loss")
    assert [e.step for e in losses] == [5, 10]
    assert losses[-1].value == pytest.approx(trainer.history[-1]["loss"], rel=1e-5)


def test_steps_means_training_steps_and_policy_steps_the_sampler(dataset, tmp_path):
    """'steps' names both TrainConfig.steps and PolicyConfig.steps (DDIM): a plain key trains,
    a prefixed one routes explicitly."""
    from mode.train import prepare_run
    run = prepare_run(dataset.path, tmp_path / "a", chunk=5,
                      overrides={"steps": 123, "embed_dim": 32, "n_heads": 4})
    assert run.train_config.steps == 123 and run.policy.config.steps == 10
    run = prepare_run(dataset.path, tmp_path / "b", chunk=5,
                      overrides={"policy.steps": 4, "train.steps": 7, "model.embed_dim": 32,
                                 "n_heads": 4})
    assert run.train_config.steps == 7 and run.policy.config.steps == 4
    assert run.policy.config.model.embed_dim == 32
    with pytest.raises(ValueError, match="unknown override"):
        prepare_run(dataset.path, tmp_path / "c", chunk=5, overrides={"policy.lr": 1.0})


def test_weight_decay_spares_biases_norm_gains_and_embeddings():
    model = mode.MoDE(mode.MoDEConfig.preset("small", n_layers=1, shared_expert=True))
    decay, no_decay = param_groups(model, 0.05)
    names = {id(p): n for n, p in model.named_parameters()}
    decayed = {names[id(p)] for p in decay["params"]}
    exempt = {names[id(p)] for p in no_decay["params"]}
    assert decay["weight_decay"] == 0.05 and no_decay["weight_decay"] == 0.0
    # The experts' stacked biases are [E, 2H] matrices by shape but biases by role.
    assert "blocks.0.moe.experts.b_in" in exempt and "blocks.0.moe.shared.b_in" in exempt
    assert {"pos_emb", "norm.weight", "head.bias", "blocks.0.attn.qkv.bias"} <= exempt
    assert {"blocks.0.moe.experts.w_in", "blocks.0.moe.experts.w_out", "blocks.0.attn.qkv.weight",
            "head.weight"} <= decayed
    assert decayed | exempt == set(names.values()) and not decayed & exempt


def test_compile_auto_compiles_long_cpu_runs_only(dataset, tmp_path, monkeypatch):
    from mode.train.config import COMPILE_MIN_STEPS
    from mode.train.trainer import compile_wanted
    cpu = torch.device("cpu")
    monkeypatch.setenv("CXX", "c++")
    monkeypatch.setattr("shutil.which", lambda name: f"/usr/bin/{name}")
    assert not compile_wanted(quick(steps=COMPILE_MIN_STEPS - 1), cpu)
    assert compile_wanted(quick(steps=COMPILE_MIN_STEPS), cpu)
    assert not compile_wanted(quick(steps=COMPILE_MIN_STEPS), torch.device("cuda"))
    assert compile_wanted(quick(steps=5, compile="on"), cpu)
    assert not compile_wanted(quick(steps=COMPILE_MIN_STEPS, compile="off"), cpu)
    monkeypatch.setattr("shutil.which", lambda name: None)        # no C++ compiler: eager
    assert not compile_wanted(quick(steps=COMPILE_MIN_STEPS), cpu)
    assert quick(compile=True).compile == "on" and quick(compile=False).compile == "off"
    with pytest.raises(ValueError, match="TrainConfig.compile='fast'"):
        quick(compile="fast")


def test_compiled_training_follows_eager_training(dataset, tmp_path):
    """compile='on': the same losses and weights as eager to float tolerance, and checkpoints
    with the eager parameter names (a compiled run's policy loads into an eager one)."""
    runs = {}
    for how in ("off", "on"):
        torch.manual_seed(0)
        trainer = Trainer(tiny_policy(dataset), dataset, quick(steps=4, compile=how,
                                                                ckpt_every=4), tmp_path / how)
        runs[how] = (trainer.fit(), trainer.compiled)
    assert runs["on"][1] and not runs["off"][1]
    for a, b in zip(runs["off"][0], runs["on"][0]):
        assert a["loss"] == pytest.approx(b["loss"], rel=1e-4, abs=1e-6)
    eager = mode.MoDEPolicy.from_pretrained(tmp_path / "off" / "policy").state_dict()
    compiled = mode.MoDEPolicy.from_pretrained(tmp_path / "on" / "policy").state_dict()
    assert eager.keys() == compiled.keys()
    for k in eager:
        torch.testing.assert_close(compiled[k], eager[k], atol=1e-4, rtol=1e-4)
