"""DP-CNN and DP-T: causality as designed, the bimodal toy, save/load, analytic parameter
counts, and a clear refusal from compile_cached."""

from __future__ import annotations

import pytest
import torch

import mode
from mode.nn.registry import build_denoiser, preset
from policy_fixtures import make_file, tiny_policy


def small(arch, **kw):
    base = dict(action_dim=3, action_horizon=10, goal_dim=6, obs_dim=5, n_obs_tokens=2)
    if arch == "dp-cnn":
        base.update(down_dims=[16, 32, 64], n_groups=8, noise_embed_dim=16)
    else:
        base.update(embed_dim=32, n_layers=2, n_heads=4, dropout=0.0)
    base.update(kw)
    return preset(arch, "small", **base)


def cond_for(cfg, B):
    return {"goal": torch.randn(B, cfg.goal_dim), "obs": torch.randn(B, cfg.n_obs_tokens, cfg.obs_dim)}


@pytest.mark.parametrize("arch", ["dp-cnn", "dp-t"])
def test_causality_as_designed(arch):
    """DP-T: output step t depends on noisy steps <= t only. DP-CNN: every step sees the chunk."""
    cfg = small(arch)
    model = build_denoiser(cfg).eval()
    x = torch.randn(2, 10, 3)
    c = torch.full((2,), 0.3)
    cond = cond_for(cfg, 2)
    base = model(x, c, cond).out
    x2 = x.clone()
    x2[:, 6] += 1.0
    moved = (model(x2, c, cond).out - base).abs().amax(dim=(0, 2))        # per step [10]
    assert moved[6:].min() > 1e-6
    if arch == "dp-t":
        assert moved[:6].max() == 0
    else:
        assert moved[:6].min() > 1e-6


@pytest.mark.parametrize("arch", ["dp-cnn", "dp-t"])
def test_baselines_learn_the_bimodal_toy(arch):
    torch.manual_seed(0)
    cfg = small(arch, action_dim=2, action_horizon=1, goal_dim=2, n_obs_tokens=0)
    model = build_denoiser(cfg)
    edm = mode.EDM.for_model(model)
    opt = torch.optim.AdamW(model.parameters(), lr=2e-3, weight_decay=0.0)
    centres = torch.tensor([[-0.6, -0.6], [0.6, 0.6]])
    g = torch.Generator().manual_seed(0)
    B = 256
    for _ in range(400):
        a = centres[torch.randint(0, 2, (B,), generator=g)] + 0.05 * torch.randn(B, 2, generator=g)
        loss, _ = edm.loss(model.train(), a.unsqueeze(1), {"goal": torch.zeros(B, 2)}, generator=g)
        opt.zero_grad()
        loss.backward()
        opt.step()
    n = 1000
    out = mode.sample(model.eval(), {"goal": torch.zeros(n, 2)},
                      torch.randn(n, 1, 2, generator=g)).squeeze(1)
    dist = torch.cdist(out, centres)
    near = dist.min(dim=1).values < 0.25
    assert float(near.float().mean()) > 0.8
    share = float((dist.argmin(dim=1)[near] == 0).float().mean())
    assert 0.3 < share < 0.7


def dp_t_count(cfg) -> int:
    D, A, T = cfg.embed_dim, cfg.action_dim, cfg.action_horizon
    layer = (4 * D * D + 4 * D) * 2 + (8 * D * D + 5 * D) + 3 * 2 * D   # self, cross, FF, norms
    return (cfg.n_layers * layer + A * D + D + T * D + 2 * D + D * D + cfg.goal_dim * D + D
            + cfg.obs_dim * D + D + cfg.n_cond_tokens * D + 8 * D * D + 5 * D + 2 * D + D * A + A)


def dp_cnn_count(cfg) -> int:
    k, C = cfg.kernel_size, cfg.cond_dim

    def res(cin, cout):
        return (cin * cout * k + cout + 2 * cout + cout * cout * k + cout + 2 * cout
                + C * 2 * cout + 2 * cout + (cin * cout + cout if cin != cout else 0))
    E = cfg.noise_embed_dim
    total = 2 * E + E * E + E * 4 * E + 4 * E + 4 * E * E + E     # noise embedding + MLP
    dims = [cfg.action_dim, *cfg.down_dims]
    levels = list(zip(dims[:-1], dims[1:]))
    for i, (cin, cout) in enumerate(levels):
        total += res(cin, cout) + res(cout, cout)
        if i < len(levels) - 1:
            total += cout * cout * 3 + cout                          # downsample conv
    total += 2 * res(dims[-1], dims[-1])
    for cin, cout in reversed(levels[1:]):
        total += res(2 * cout, cin) + res(cin, cin) + cin * cin * 4 + cin
    s = cfg.down_dims[0]
    return total + s * s * k + s + 2 * s + s * cfg.action_dim + cfg.action_dim


@pytest.mark.parametrize("name", ["small", "paper"])
def test_parameter_counts_match_the_analytic_formula(name):
    layout = dict(action_dim=7, action_horizon=10, goal_dim=512, obs_dim=512, n_obs_tokens=2)
    for arch, formula in (("dp-t", dp_t_count), ("dp-cnn", dp_cnn_count)):
        cfg = preset(arch, name, **layout)
        counts = mode.count_parameters(build_denoiser(cfg))
        assert counts["total"] == counts["active"] == formula(cfg), arch
    if name == "paper":        # stated beside the paper's 194M (DP-T) and 321M (DP-CNN)
        assert mode.count_parameters(build_denoiser(preset("dp-t", "paper", **layout)))["total"] \
            == 144_900_103
        assert mode.count_parameters(build_denoiser(preset("dp-cnn", "paper", **layout)))[
            "total"] == 295_915_271


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    path = make_file(tmp_path_factory.mktemp("data") / "demos.hdf5", n_per_task=2)
    return mode.DemoDataset(path, ["state"], chunk=5)


@pytest.mark.parametrize("arch, overrides", [
    ("dp-cnn", dict(down_dims=[16, 32], n_groups=8, noise_embed_dim=16)),
    ("dp-t", dict(embed_dim=32, n_layers=2, n_heads=4, dropout=0.0))])
def test_baseline_policies_round_trip_and_refuse_caching(dataset, tmp_path, arch, overrides):
    from mode.data import collate
    policy = tiny_policy(dataset, architecture=arch, model_overrides=overrides,
                         replace_model_overrides=True)
    assert policy.config.architecture == arch
    batch = collate([dataset[i] for i in range(4)], policy.config)
    loss, info = policy(batch)
    loss.backward()
    assert float(info["lb_loss"]) == 0.0
    policy.save_pretrained(tmp_path / "p")
    loaded = mode.MoDEPolicy.from_pretrained(tmp_path / "p")
    assert loaded.config.to_dict() == policy.config.to_dict()
    obs = {k: v for k, v in batch.items() if k not in ("action", "action_mask")}
    noise = torch.randn(4, 5, 3)
    assert torch.equal(policy.eval().predict_action_chunk(obs, noise=noise),
                       loaded.predict_action_chunk(obs, noise=noise))
    with pytest.raises(mode.NotCacheableError, match="no noise-routed experts"):
        mode.compile_cached(loaded, precision="float32")


def test_mode_train_with_a_baseline_architecture(dataset, tmp_path, capsys):
    from mode.cli import main
    out = tmp_path / "run"
    assert main(["train", "--data", dataset.path, "--out", str(out), "--arch", "dp-t",
                 "--chunk", "5", "steps=3", "batch_size=4", "embed_dim=32", "n_layers=1",
                 "n_heads=4", "progress=false", "ckpt_every=3"]) == 0
    policy = mode.MoDEPolicy.from_pretrained(out / "policy")
    assert policy.config.architecture == "dp-t" and policy.config.model.n_layers == 1
    with pytest.raises(SystemExit, match="unknown override"):      # a MoDE-only field
        main(["train", "--data", dataset.path, "--out", str(out), "--arch", "dp-cnn",
              "n_experts=4"])
