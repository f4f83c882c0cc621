"""Dataset mixtures: sampling by weight, per-member normalisation, padding with masks, training,
save/load, exact resume, and fine-tuning a mixture policy on one member."""

from __future__ import annotations

import pytest
import torch

import mode
from mode.data.mixture import MixtureDataset
from mode.train import Trainer, prepare_run
from policy_fixtures import make_file

TINY = dict(embed_dim=32, n_layers=2, n_heads=4, attn_dropout=0.0, resid_dropout=0.0,
            mlp_dropout=0.0, task_dim=16, batch_size=16, progress=False, ckpt_every=5,
            lr=1e-3, steps=30, seed=2)


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("mix")
    return (make_file(d / "a.hdf5", n_per_task=3),                              # state 6, act 3
            make_file(d / "b.hdf5", n_per_task=3, state_dim=4, action_dim=2, seed=1))


def members(files):
    return [mode.DemoDataset(p, ["state"], chunk=5) for p in files]


def test_members_are_sampled_at_their_weights(files):
    mix = MixtureDataset(members(files), [3.0, 1.0])
    ids = torch.tensor([mix.locate(i)[0] for s in range(300)
                        for i in mix.batch_indices(64, seed=0, step=s)])
    assert float((ids == 1).float().mean()) == pytest.approx(0.25, abs=0.015)
    assert mix.batch_indices(64, 0, 7) == mix.batch_indices(64, 0, 7)      # resumable
    assert mix.batch_indices(64, 0, 7) != mix.batch_indices(64, 0, 8)
    with pytest.raises(ValueError, match="positive weight"):
        MixtureDataset(members(files), [1.0, 0.0])


def test_padding_and_per_member_normalisation(files):
    a, b = members(files)
    mix = MixtureDataset([a, b])
    assert mix.action_dim == 3 and mix.obs_shapes["state"] == (6,)
    item = mix[len(a) + 4]                                  # a window of member b
    raw = b[4]
    assert item["dataset_id"] == 1
    assert torch.equal(item["actions"][:, :2], raw["actions"])
    assert torch.all(item["actions"][:, 2] == 0)
    assert torch.equal(item["obs"]["state"][:4], raw["obs"]["state"].float())
    assert torch.all(item["obs"]["state"][4:] == 0)
    stats = mix.stats(["state"])
    own = mode.NormStats.compute(b, ["state"])
    torch.testing.assert_close(stats.normalize_actions(item["actions"], 1)[:, :2],
                               own.normalize_actions(raw["actions"]))
    assert torch.all(stats.normalize_actions(item["actions"], 1)[:, 2] == 0)
    torch.testing.assert_close(stats.normalize_state("state", item["obs"]["state"], 1)[:4],
                               own.normalize_state("state", raw["obs"]["state"].float()))
    assert torch.equal(stats.action_dim_mask(torch.tensor([0, 1]), 2),
                       torch.tensor([[1.0, 1, 1], [1, 1, 0]]))
    back = stats.member(1)
    torch.testing.assert_close(back.action_min, own.action_min)
    with pytest.raises(ValueError, match="dataset_id"):
        stats.normalize_actions(item["actions"])


def test_the_loss_ignores_padded_action_dimensions():
    class Fixed(torch.nn.Module):
        cfg = mode.MoDEConfig(embed_dim=8, n_layers=1, n_heads=2, lb_weight=0.0)

        def __init__(self, out):
            super().__init__()
            self.value = out

        def forward(self, x, c, cond, generator=None):
            from mode.nn import DenoiserOutput
            return DenoiserOutput(self.value, torch.zeros(()), [])

    edm = mode.EDM()
    actions = torch.zeros(2, 4, 3)
    mask = torch.tensor([[1.0, 1, 1], [1, 1, 0]])
    a = torch.zeros(2, 4, 3)
    b = a.clone()
    b[1, :, 2] = 100.0                            # garbage on sample 1's padded dimension
    la, _ = edm.loss(Fixed(a), actions, {}, generator=torch.Generator().manual_seed(0),
                     dim_mask=mask)
    lb, _ = edm.loss(Fixed(b), actions, {}, generator=torch.Generator().manual_seed(0),
                     dim_mask=mask)
    assert la == lb


def test_mixture_training_save_load_resume_and_fine_tuning(files, tmp_path):
    run = prepare_run([(files[0], 3.0), (files[1], 1.0)], tmp_path / "mix", chunk=5,
                      overrides=TINY)
    policy = run.policy
    assert policy.stats.is_mixture and policy.config.action_dim == 3
    history = Trainer(policy, run.dataset, run.train_config, tmp_path / "mix").fit()
    first, last = (sum(h["loss"] for h in part) / 5 for part in (history[:5], history[-5:]))
    assert last < first
    # an interrupted mixture run resumes onto the same losses
    again = prepare_run([(files[0], 3.0), (files[1], 1.0)], tmp_path / "split", chunk=5,
                        overrides=TINY)
    Trainer(again.policy, again.dataset, again.train_config, tmp_path / "split").fit(stop_at=12)
    again = prepare_run([(files[0], 3.0), (files[1], 1.0)], tmp_path / "split", chunk=5,
                        overrides=TINY)
    resumed = Trainer(again.policy, again.dataset, again.train_config,
                      tmp_path / "split").fit(resume=True)
    assert [h["loss"] for h in resumed] == pytest.approx([h["loss"] for h in history], rel=1e-5)

    loaded = mode.MoDEPolicy.from_pretrained(tmp_path / "mix" / "policy")
    assert loaded.stats.is_mixture
    task = sorted(set(run.dataset.instructions.values()))[0]
    obs_b = {"observation.state": torch.randn(2, 4), "task": [task] * 2, "dataset_id": 1}
    noise = torch.randn(2, 5, 3)
    out = loaded.predict_action_chunk(obs_b, noise=noise)
    assert out.shape == (2, 5, 2)                   # member b's own action size
    # Exactly member b's un-normalisation of the network's chunk (member a's, or a dropped
    # sample, would give other values).
    raw = mode.sample(loaded.model.eval(), loaded.encode(obs_b), noise)
    torch.testing.assert_close(out, loaded.stats.member(1).unnormalize_actions(raw[..., :2]))
    assert not torch.allclose(out, loaded.stats.member(0).unnormalize_actions(raw)[..., :2])
    with pytest.raises(ValueError, match="dataset_id"):
        loaded.predict_action_chunk({"observation.state": torch.randn(2, 4), "task": [task] * 2})
    fast = mode.compile_cached(loaded, precision="float32")
    torch.testing.assert_close(fast.predict_action_chunk(obs_b, noise=noise), out,
                               rtol=1e-4, atol=1e-4)

    tune = prepare_run(files[1], tmp_path / "tune", init_from=tmp_path / "mix" / "policy",
                       member=1, overrides=dict(steps=4, batch_size=8, progress=False,
                                                freeze_routers=True, lr=1e-4))
    assert {tune.dataset[i]["dataset_id"] for i in range(len(tune.dataset))} == {1}
    stats_before = tune.policy.stats.to_tensors()
    Trainer(tune.policy, tune.dataset, tune.train_config, tmp_path / "tune").fit()
    tuned = mode.MoDEPolicy.from_pretrained(tmp_path / "tune" / "policy")
    for k, v in tuned.stats.to_tensors().items():
        assert torch.equal(v, stats_before[k])
    with pytest.raises(ValueError, match="--member"):
        prepare_run(files[1], tmp_path / "bad", init_from=tmp_path / "mix" / "policy")


def test_cli_mixture_weights(files, tmp_path):
    from mode.cli import main, parse_data
    assert parse_data("x.hdf5:0.5") == ("x.hdf5", 0.5)
    assert parse_data("x.hdf5") == ("x.hdf5", 1.0)
    with pytest.raises(SystemExit, match="must be > 0"):
        parse_data("x.hdf5:0")
    args = ["train", "--data", files[0], "--data", f"{files[1]}:0.5", "--out", str(tmp_path / "r"),
            "--chunk", "5"] + [f"{k}={str(v).lower() if isinstance(v, bool) else v}"
                               for k, v in {**TINY, "steps": 2}.items()]
    assert main(args) == 0
    assert mode.MoDEPolicy.from_pretrained(tmp_path / "r" / "policy").stats.n_members == 2
