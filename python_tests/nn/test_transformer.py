import pytest
import torch

import mode
from conftest import random_cond, tiny_config

VARIANTS = [
    dict(),
    dict(routing="token"),
    dict(top_k=1),
    dict(shared_expert=True),
    dict(n_experts=1, top_k=1),                       # Dense-small
    dict(n_experts=1, top_k=1, mlp_ratio=16),         # Dense-large
    dict(noise_conditioning="film"),
    dict(noise_conditioning="token"),                 # no noise-conditioned attention
    dict(noise_conditioning="attention"),             # no input noise token
    dict(noise_embedding="fourier"),
    dict(block_style="authors"),
    dict(router_sampling="token"),
    dict(router_sampling="topk"),
    dict(lb_probs="topk"),
    dict(router="linear"),                            # the paper's softmax(e W_R)
    dict(n_obs_tokens=0),
]


def call(model, x, sigma, cond):
    return model(x, torch.as_tensor(sigma).expand(x.shape[0]).log() / 4, cond)


@pytest.mark.parametrize("overrides", VARIANTS, ids=lambda d: ",".join(f"{k}={v}" for k, v in d.items()) or "mode")
def test_every_variant_trains_and_samples(overrides):
    cfg = tiny_config(**overrides)
    model = mode.MoDE(cfg)
    cond = random_cond(cfg, 3)
    actions = torch.randn(3, cfg.action_horizon, cfg.action_dim)
    loss, info = mode.EDM.for_model(model).loss(model.train(), actions, cond)
    loss.backward()
    assert torch.isfinite(loss)
    out = mode.sample(model.eval(), cond, torch.randn(3, cfg.action_horizon, cfg.action_dim), steps=3)
    assert out.shape == (3, cfg.action_horizon, cfg.action_dim) and torch.isfinite(out).all()
    if cfg.has_router:
        assert info["lb_loss"] > 0
    else:
        assert info["lb_loss"] == 0


@pytest.mark.parametrize("overrides", VARIANTS, ids=lambda d: ",".join(f"{k}={v}" for k, v in d.items()) or "mode")
def test_gradient_reaches_the_router_and_exactly_the_chosen_experts(overrides):
    cfg = tiny_config(**overrides, attn_dropout=0.0, resid_dropout=0.0, mlp_dropout=0.0)
    model = mode.MoDE(cfg).train()
    x = torch.randn(2, cfg.action_horizon, cfg.action_dim)
    out = model(x, torch.randn(2), random_cond(cfg, 2), torch.Generator().manual_seed(1))
    out.out.square().mean().backward()          # no balance loss: the router learns from F
    for block, routing in zip(model.blocks, out.routing):
        moe = block.moe
        if moe.router is None:
            assert routing is None
        elif cfg.routed_top_k == 1:
            # One routed expert renormalised to weight 1: F carries no router gradient (top-1
            # and shared-expert routers learn through the balance loss alone; see select_experts).
            assert all(p.grad is None or p.grad.abs().max() < 1e-9     # rounding only
                       for p in moe.router.parameters())
        else:
            assert all(p.grad is not None and p.grad.abs().sum() > 0
                       for p in moe.router.parameters())
        chosen = set(range(moe.experts.n_experts)) if routing is None else \
            set(routing.ids.unique().tolist())
        for name in ("w_in", "b_in", "w_out"):
            grad = getattr(moe.experts, name).grad
            for e in range(moe.experts.n_experts):
                assert (grad[e].abs().sum() > 0) == (e in chosen), (name, e, chosen)
        if moe.shared is not None:
            assert moe.shared.w_in.grad.abs().sum() > 0


def test_linear_router_is_one_linear_map_of_the_noise_embedding():
    model = mode.MoDE(tiny_config(router="linear"))
    router = model.blocks[0].moe.router
    assert [type(m) for m in router.net] == [torch.nn.Linear]
    e = torch.randn(3, model.cfg.embed_dim)
    expected = torch.softmax(e @ router.net[0].weight.T + router.net[0].bias, dim=-1)
    torch.testing.assert_close(router(e), expected)
    with pytest.raises(ValueError, match="MoDEConfig.router='conv'"):
        tiny_config(router="conv")


def test_freeze_routers_stops_router_gradients_and_the_balance_loss():
    model = mode.MoDE(tiny_config())
    model.freeze_routers()
    assert model.cfg.lb_weight == 0.0
    assert all(not p.requires_grad for b in model.blocks for p in b.moe.router.parameters())
    model.train()
    a = model(torch.randn(2, 5, 3), torch.zeros(2), random_cond(model.cfg, 2)).routing[0].ids
    b = model(torch.randn(2, 5, 3), torch.zeros(2), random_cond(model.cfg, 2)).routing[0].ids
    assert torch.equal(a, b)                    # deterministic top-k in training too


@pytest.mark.parametrize("overrides", [dict(), dict(routing="token"), dict(noise_conditioning="film")])
def test_causality(overrides):
    cfg = tiny_config(**overrides)
    model = mode.MoDE(cfg).eval()
    cond = random_cond(cfg, 2)
    x = torch.randn(2, cfg.action_horizon, cfg.action_dim)
    base = call(model, x, 0.7, cond).out
    for j in range(cfg.action_horizon):
        x2 = x.clone()
        x2[:, j] += 3.0 * torch.randn(2, cfg.action_dim)
        out = call(model, x2, 0.7, cond).out
        torch.testing.assert_close(out[:, :j], base[:, :j], rtol=0, atol=1e-6)
        assert (out[:, j:] - base[:, j:]).abs().amax() > 1e-4


def sharpen_routers(model, factor=200.0):
    """Random routers are almost uniform; scale their last layer so content changes would show."""
    with torch.no_grad():
        for block in model.blocks:
            block.moe.router.net[2].weight.mul_(factor)


def test_noise_routing_depends_on_sigma_only():
    cfg = tiny_config(n_layers=3)
    model = mode.MoDE(cfg).eval()
    sharpen_routers(model)
    sigma = torch.tensor([0.05, 0.05, 3.0, 3.0])
    ref = model(torch.randn(4, cfg.action_horizon, cfg.action_dim), sigma.log() / 4,
                random_cond(cfg, 4)).routing
    for _ in range(5):
        r = model(torch.randn(4, cfg.action_horizon, cfg.action_dim) * 10, sigma.log() / 4,
                  random_cond(cfg, 4)).routing
        for a, b in zip(ref, r):
            assert torch.equal(a.ids, b.ids)
            torch.testing.assert_close(a.weights, b.weights, rtol=0, atol=0)
    # Every token of a sample shares the decision, and the decision can change with sigma.
    for layer in ref:
        assert (layer.ids == layer.ids[:, :1]).all()
    sigmas = torch.exp(torch.linspace(-7, 4.4, 64))
    r = model(torch.zeros(64, cfg.action_horizon, cfg.action_dim), sigmas.log() / 4,
              random_cond(cfg, 64)).routing
    assert any(len({tuple(row) for row in layer.ids[:, 0].sort(-1).values.tolist()}) > 1
               for layer in r)


def test_token_routing_depends_on_content():
    cfg = tiny_config(routing="token")
    model = mode.MoDE(cfg).eval()
    sharpen_routers(model)
    sigma = torch.full((4,), 0.5)
    a = model(torch.randn(4, cfg.action_horizon, cfg.action_dim), sigma.log() / 4, random_cond(cfg, 4))
    b = model(torch.randn(4, cfg.action_horizon, cfg.action_dim), sigma.log() / 4, random_cond(cfg, 4))
    assert any(not torch.equal(ra.ids, rb.ids) for ra, rb in zip(a.routing, b.routing))


def test_eval_routing_is_deterministic_and_training_routing_samples():
    cfg = tiny_config()
    model = mode.MoDE(cfg)
    x = torch.randn(256, cfg.action_horizon, cfg.action_dim)
    c = torch.full((256,), -0.2)
    cond = random_cond(cfg, 256)
    model.eval()
    r1, r2 = model(x, c, cond).routing, model(x, c, cond).routing
    assert all(torch.equal(a.ids, b.ids) for a, b in zip(r1, r2))
    assert all((a.ids[:, 0] == a.ids[0, 0]).all() for a in r1)
    model.train()
    g = torch.Generator().manual_seed(3)
    r = model(x, c, cond, generator=g).routing
    # Near-uniform router at init: 256 per-sample draws at one sigma must use several pairs.
    pairs = {tuple(sorted(row)) for row in r[0].ids[:, 0].tolist()}
    assert len(pairs) >= 4
    assert all((layer.ids[..., 0] != layer.ids[..., 1]).all() for layer in r)


@pytest.mark.parametrize("routing", ["noise", "token"])
def test_topk_router_sampling_trains_on_the_routes_evaluation_uses(routing):
    cfg = tiny_config(router_sampling="topk", routing=routing, attn_dropout=0.0,
                      resid_dropout=0.0, mlp_dropout=0.0)
    model = mode.MoDE(cfg)
    x = torch.randn(64, cfg.action_horizon, cfg.action_dim)
    c = torch.linspace(-2.0, 1.0, 64)
    cond = random_cond(cfg, 64)
    trained = model.train()(x, c, cond, generator=torch.Generator().manual_seed(3))
    evaluated = model.eval()(x, c, cond)
    for a, b in zip(trained.routing, evaluated.routing):
        assert torch.equal(a.ids, b.ids) and torch.equal(a.weights, b.weights)
    torch.testing.assert_close(trained.out, evaluated.out)
    # The sampled default draws other pairs from the same near-uniform router.
    model.cfg.router_sampling = "sample"
    sampled = model.train()(x, c, cond, generator=torch.Generator().manual_seed(3))
    assert any(not torch.equal(a.ids, b.ids) for a, b in zip(sampled.routing, evaluated.routing))


def test_gradients_reach_the_router_without_the_balance_loss():
    cfg = tiny_config(lb_weight=0.0, attn_dropout=0.0, resid_dropout=0.0, mlp_dropout=0.0)
    model = mode.MoDE(cfg).train()
    loss, _ = mode.EDM.for_model(model).loss(model, torch.randn(8, cfg.action_horizon, cfg.action_dim),
                                             random_cond(cfg, 8))
    loss.backward()
    for block in model.blocks:
        assert block.moe.router.net[0].weight.grad.abs().sum() > 0


def test_noise_token_and_noise_conditioned_attention():
    cfg = tiny_config()
    model = mode.MoDE(cfg).eval()
    x = torch.randn(1, cfg.action_horizon, cfg.action_dim)
    c = torch.tensor([0.3])
    cond = random_cond(cfg, 1)
    e = model.noise_emb(c)
    # The affine noise embedding: e(c) = W2 (w1 c + b1), affine in c = ln(sigma) / 4.
    e0, e1, e2 = (model.noise_emb(torch.tensor([v])) for v in (0.0, 1.0, 2.0))
    torch.testing.assert_close(e2 - e1, e1 - e0, atol=1e-6, rtol=0)
    # The first token entering block 0 is the noise embedding itself.
    seen = {}

    def hook(module, args, out):
        seen["x"] = args[0]

    model.blocks[0].register_forward_hook(hook)
    model(x, c, cond)
    torch.testing.assert_close(seen["x"][:, 0], e)


def test_input_validation_names_the_problem():
    cfg = tiny_config()
    model = mode.MoDE(cfg).eval()
    x = torch.randn(2, cfg.action_horizon, cfg.action_dim)
    c = torch.zeros(2)
    cond = random_cond(cfg, 2)
    with pytest.raises(ValueError, match=r"x: expected \[B, 5, 3\]"):
        model(torch.randn(2, 4, 3), c, cond)
    with pytest.raises(ValueError, match="missing keys \\['obs'\\]"):
        model(x, c, {"goal": cond["goal"]})
    with pytest.raises(ValueError, match="unknown keys \\['image'\\]"):
        model(x, c, {**cond, "image": cond["goal"]})
    with pytest.raises(ValueError, match=r"cond\['goal'\]: expected shape \[2, 6\]"):
        model(x, c, {**cond, "goal": torch.randn(2, 5)})
    with pytest.raises(ValueError, match="c_noise"):
        model(x, torch.zeros(3), cond)
    with pytest.raises(ValueError, match="training mode"):
        mode.sample(model.train(), cond, x)
    with pytest.raises(ValueError, match="noise: must be a finite"):
        mode.sample(model.eval(), cond, torch.full_like(x, float("nan")))


def analytic_counts(cfg):
    D, L, H, hd = cfg.embed_dim, cfg.n_layers, cfg.expert_hidden, cfg.head_dim
    E, k, A = cfg.n_experts, cfg.top_k, cfg.action_dim
    expert = 2 * H * D + 2 * H + D * H
    router = D * 2 * D + 2 * D + 2 * D * E + E
    block = (D + 3 * D * D + 3 * D + D * D + 2 * hd + D) + E * expert + router
    embed = (D + D) + D * D + cfg.goal_dim * D + cfg.obs_dim * D + A * D + (cfg.n_tokens - 1) * D
    total = L * block + embed + D + D * A + A
    active = total - L * ((E - k) * expert + router)
    return total, active, L * block, L * (block - (E - k) * expert - router)


def test_count_parameters_paper_preset_matches_the_formula():
    cfg = mode.MoDEConfig.preset("paper")
    with torch.device("meta"):
        model = mode.MoDE(cfg)
    counts = mode.count_parameters(model)
    total, active, blocks_total, blocks_active = analytic_counts(cfg)
    assert counts == {"total": total, "active": active}
    # MODE_FACTS section 7: the transformer (blocks) has ~453M total, ~235M active parameters.
    assert blocks_total == pytest.approx(453e6, rel=0.005)
    assert blocks_active == pytest.approx(235e6, rel=0.005)


def test_count_parameters_variants():
    D, L = 32, 2
    expert = 12 * D * D + 8 * D
    base = mode.count_parameters(mode.MoDE(tiny_config()))
    top1 = mode.count_parameters(mode.MoDE(tiny_config(top_k=1)))
    assert base["total"] == top1["total"]
    assert base["active"] - top1["active"] == L * expert
    token = mode.count_parameters(mode.MoDE(tiny_config(routing="token")))
    router = D * 2 * D + 2 * D + 2 * D * 4 + 4
    assert token["active"] - base["active"] == L * router
    dense = mode.count_parameters(mode.MoDE(tiny_config(n_experts=1, top_k=1)))
    assert dense["total"] == dense["active"]
    assert base["total"] - dense["total"] == L * (3 * expert + router)


def test_rmsnorm_values_and_zero_input_gradient():
    norm = mode.nn.RMSNorm(4, eps=1e-6)
    x = torch.tensor([[1.0, -2.0, 3.0, -4.0], [0.0, 0.0, 0.0, 0.0]], requires_grad=True)
    y = norm(x)
    rms = (30.0 / 4) ** 0.5
    torch.testing.assert_close(y[0], x[0].detach() / rms)
    assert (y[1] == 0).all()
    y.sum().backward()
    assert torch.isfinite(x.grad).all()


@pytest.mark.parametrize("conditioning, adds_e", [("token+attention", True), ("attention", True),
                                                   ("token", False)])
def test_noise_embedding_enters_every_attention(conditioning, adds_e):
    cfg = tiny_config(n_layers=3, noise_conditioning=conditioning)
    model = mode.MoDE(cfg).eval()
    c = torch.tensor([0.4, -1.0])
    e = model.noise_emb(c).unsqueeze(1)
    seen = []
    for block in model.blocks:  # record each block's input, then its attention's input
        block.register_forward_pre_hook(lambda m, args: seen.append(args[0]))
        block.attn.register_forward_pre_hook(lambda m, args: seen.append(args[0]))
    model(torch.randn(2, cfg.action_horizon, cfg.action_dim), c, random_cond(cfg, 2))
    assert len(seen) == 2 * cfg.n_layers
    for i, block in enumerate(model.blocks):
        block_in, attn_in = seen[2 * i], seen[2 * i + 1]
        expected = block.attn_norm(block_in) + (e if adds_e else 0)
        torch.testing.assert_close(attn_in, expected)
