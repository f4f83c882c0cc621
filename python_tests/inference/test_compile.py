"""compile_cached equals the uncached eval-mode reference; the route table follows the weights."""

import gc

import pytest
import torch

import mode
from mode.diffusion import get_sigmas
from mode.inference import native
from conftest import random_cond, tiny_config

VARIANTS = [dict(), dict(top_k=1), dict(shared_expert=True), dict(n_experts=1, top_k=1),
            dict(noise_conditioning="film"), dict(noise_conditioning="token"),
            dict(noise_conditioning="attention"), dict(block_style="authors"),
            dict(noise_embedding="fourier"), dict(router="linear"), dict(n_obs_tokens=0)]


def trained_like(model, seed=0):
    """Random routers are near-uniform; spread every weight so routes differ between steps."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in model.parameters():
            p.add_(0.05 * torch.randn(p.shape, generator=g))
        for block in model.blocks:
            if block.moe.router is not None:
                block.moe.router.net[-1].weight.mul_(40)
    return model.eval()


@pytest.mark.parametrize("backend", ["native", "torch"])
@pytest.mark.parametrize("overrides", VARIANTS,
                         ids=lambda d: ",".join(f"{k}={v}" for k, v in d.items()) or "mode")
def test_fp32_cached_sampling_equals_the_reference(overrides, backend):
    cfg = tiny_config(n_layers=3, **overrides)
    model = trained_like(mode.MoDE(cfg))
    cond = random_cond(cfg, 3)
    noise = torch.randn(3, cfg.action_horizon, cfg.action_dim)
    for schedule, steps in (("exponential", 10), ("karras", 4)):
        ref = mode.sample(model, cond, noise, steps=steps, schedule=schedule)
        fast = mode.compile_cached(model, steps=steps, schedule=schedule, backend=backend,
                                     precision="float32")
        got = fast.sample(cond, noise)
        assert (got - ref).abs().max() <= 1e-4
        if cfg.has_router and schedule == "exponential":
            # The routes really change along the schedule: a wrong step of the table would show.
            assert len({tuple(r) for r in fast.table.ids.flatten(1).tolist()}) > 1


def test_small_preset_cached_equals_reference_over_ten_steps():
    cfg = mode.MoDEConfig.preset("small", n_layers=2)
    model = trained_like(mode.MoDE(cfg))
    cond = random_cond(cfg, 2)
    noise = torch.randn(2, cfg.action_horizon, cfg.action_dim)
    fast = mode.compile_cached(model, precision="float32")
    ref = mode.sample(model, cond, noise)
    assert (fast.sample(cond, noise) - ref).abs().max() <= 1e-4
    # The routes really change along the schedule in this model (a real test of the table).
    assert len({tuple(r) for r in fast.table.ids[:, 0].tolist()}) > 1


def test_route_table_matches_eval_routing_at_each_step():
    cfg = tiny_config(n_layers=3)
    model = trained_like(mode.MoDE(cfg))
    sigmas = get_sigmas("exponential", 10)
    table = mode.RouteTable.build(model, sigmas)
    assert table.ids.shape == (10, 3, 2) and table.matches(sigmas)
    assert not table.matches(get_sigmas("exponential", 10, sigma_min=2e-3))
    for i in range(10):
        s = torch.full((2,), float(sigmas[i]))
        routing = model(torch.randn(2, cfg.action_horizon, cfg.action_dim), s.log() / 4,
                        random_cond(cfg, 2)).routing
        for layer, r in enumerate(routing):
            ids, w = table.lookup(i, layer)
            assert torch.equal(r.ids[0, 0], ids)
            torch.testing.assert_close(r.weights[0, 0], w)
    assert table.usage().sum() == 10 * 3 * 2
    with pytest.raises(IndexError):
        table.lookup(10, 0)


def test_token_routing_is_refused():
    model = mode.MoDE(tiny_config(routing="token")).eval()
    with pytest.raises(mode.NotCacheableError, match="routing='token'"):
        mode.compile_cached(model, precision="float32")


def test_bad_arguments():
    model = mode.MoDE(tiny_config()).eval()
    with pytest.raises(ValueError, match="weights='float8'"):
        mode.compile_cached(model, dtype="float8")          # dtype: an alias of weights
    with pytest.raises(ValueError, match="weights='float8'"):
        mode.compile_cached(model, weights="float8")
    with pytest.raises(ValueError, match="disagree"):
        mode.compile_cached(model, weights="int8", dtype="bfloat16")
    with pytest.raises(ValueError, match="native backend only"):
        mode.compile_cached(model, weights="int8", backend="torch")
    with pytest.raises(ValueError, match="backend"):
        mode.compile_cached(model, backend="gpu")
    fast = mode.compile_cached(model, precision="float32")
    cfg = model.cfg
    with pytest.raises(ValueError, match="noise: expected"):
        fast.sample(random_cond(cfg, 1), torch.randn(1, 4, 3))
    with pytest.raises(ValueError, match="missing keys"):
        fast.sample({"goal": torch.randn(1, cfg.goal_dim)}, torch.randn(1, 5, 3))


def test_weight_changes_rebuild_the_table():
    cfg = tiny_config(n_layers=2)
    model = trained_like(mode.MoDE(cfg))
    fast = mode.compile_cached(model, precision="float32")
    cond = random_cond(cfg, 2)
    noise = torch.randn(2, cfg.action_horizon, cfg.action_dim)
    fast.sample(cond, noise)
    assert fast.rebuilds == 0
    # An optimizer step (in-place update).
    model.train()
    loss, _ = mode.EDM.for_model(model).loss(model, torch.randn(4, 5, 3), random_cond(cfg, 4))
    loss.backward()
    torch.optim.SGD(model.parameters(), lr=10.0).step()
    model.eval()
    torch.testing.assert_close(fast.sample(cond, noise), mode.sample(model, cond, noise),
                               atol=1e-4, rtol=0)
    assert fast.rebuilds == 1
    # load_state_dict of other weights (e.g. an EMA copy).
    other = trained_like(mode.MoDE(cfg), seed=7)
    model.load_state_dict(other.state_dict())
    torch.testing.assert_close(fast.sample(cond, noise), mode.sample(model, cond, noise),
                               atol=1e-4, rtol=0)
    assert fast.rebuilds == 2
    # Swapping a parameter's storage.
    with torch.no_grad():
        block = model.blocks[0].moe.router.net[2]
        block.weight.data = -block.weight.data.clone()
    torch.testing.assert_close(fast.sample(cond, noise), mode.sample(model, cond, noise),
                               atol=1e-4, rtol=0)
    assert fast.rebuilds == 3
    fast.sample(cond, noise)
    assert fast.rebuilds == 3


def test_a_buffer_change_rebuilds_too():
    """The Fourier noise features are a buffer, not a parameter: changing them changes every
    step's noise embedding, and the compiled object must follow."""
    cfg = tiny_config(n_layers=2, noise_embedding="fourier")
    model = trained_like(mode.MoDE(cfg))
    fast = mode.compile_cached(model, precision="float32")
    cond = random_cond(cfg, 2)
    noise = torch.randn(2, cfg.action_horizon, cfg.action_dim)
    fast.sample(cond, noise)
    with torch.no_grad():
        model.noise_emb.freqs.mul_(0.5)
    torch.testing.assert_close(fast.sample(cond, noise), mode.sample(model, cond, noise),
                               atol=1e-4, rtol=0)
    assert fast.rebuilds == 1


@pytest.mark.parametrize("backend", ["native", "torch"])
def test_bfloat16_is_close(backend):
    cfg = tiny_config(n_layers=2)
    model = trained_like(mode.MoDE(cfg))
    cond = random_cond(cfg, 4)
    noise = torch.randn(4, cfg.action_horizon, cfg.action_dim)
    ref = mode.sample(model, cond, noise)
    got = mode.compile_cached(model, dtype="bfloat16", backend=backend).sample(cond, noise)
    assert got.dtype == torch.float32
    err = (got - ref).abs().max()
    # bf16 weights keep ~3 significant digits; measured errors here are ~1e-2 of the action scale.
    assert err < 0.05 * ref.abs().max()


def test_int8_weights_are_close_and_native_only():
    """int8 weights with per-row scales (activations fp32): action error over a full 10-step
    sampling of the small preset (2 layers), measured ~1e-2 of the action scale."""
    cfg = mode.MoDEConfig.preset("small", n_layers=2, action_dim=4, goal_dim=16, obs_dim=8,
                                 n_obs_tokens=1)
    model = trained_like(mode.MoDE(cfg))
    cond = random_cond(cfg, 4)
    noise = torch.randn(4, cfg.action_horizon, cfg.action_dim)
    ref = mode.sample(model, cond, noise)
    fast = mode.compile_cached(model, dtype="int8")
    err = (fast.sample(cond, noise) - ref).abs().max()
    assert err < 0.05 * ref.abs().max()
    assert fast.nbytes < 0.35 * mode.compile_cached(model, precision="float32").nbytes
    with pytest.raises(ValueError, match="native backend only"):
        mode.compile_cached(model, dtype="int8", backend="torch")


@pytest.mark.parametrize("isa", native.available_isas())
def test_every_kernel_level_gives_the_same_sampling(isa):
    """Each ISA level this CPU runs (the generic fallback included) gives the reference."""
    cfg = tiny_config(n_layers=2, shared_expert=True)
    model = trained_like(mode.MoDE(cfg))
    cond = random_cond(cfg, 2)
    noise = torch.randn(2, cfg.action_horizon, cfg.action_dim)
    ref = mode.sample(model, cond, noise)
    native.set_kernel_isa(isa)
    try:
        got = mode.compile_cached(model, precision="float32").sample(cond, noise)
    finally:
        native.set_kernel_isa("auto")
    assert (got - ref).abs().max() <= 1e-4


def test_native_block_rejects_bad_calls():
    cfg = tiny_config(n_layers=1)
    fast = mode.compile_cached(mode.MoDE(cfg).eval(), steps=3, precision="float32")
    block = fast.layers[0]
    h = torch.randn(2, cfg.n_tokens, cfg.embed_dim)
    with pytest.raises(ValueError, match="step 3 outside"):
        block(h, 3)
    with pytest.raises(ValueError, match="h: dimension 1 must be 32"):
        block(torch.randn(2, cfg.n_tokens, 31), 0)
    with pytest.raises(ValueError, match="contiguous"):
        block(h.transpose(0, 1), 0)
    before = h.clone()
    block(h, 2)
    assert not torch.equal(h, before)       # updated in place
    flat = h.reshape(-1, cfg.embed_dim).numpy()
    with pytest.raises(ValueError, match="batch \\* tokens"):     # no int64 overflow
        block._impl.forward(flat, 2 ** 62, 4, 0)


def test_native_step_rejects_bad_calls():
    cfg = tiny_config(n_layers=1)
    fast = mode.compile_cached(mode.MoDE(cfg).eval(), steps=3, precision="float32")
    step = fast.denoiser.step_kernel
    x = torch.randn(2, cfg.action_horizon, cfg.action_dim)
    cond = torch.randn(2, 3, cfg.embed_dim)                   # goal + 2 observation tokens
    with pytest.raises(ValueError, match="step 3 outside"):
        step(x, cond, 3)
    with pytest.raises(ValueError, match="cond: dimension 1 must be 3"):
        step(x, cond[:, :2], 0)
    with pytest.raises(ValueError, match="cond: dimension 0 must be 2"):
        step(x, cond[:1], 0)
    with pytest.raises(ValueError, match="x: dimension 2 must be 3"):
        step(torch.randn(2, cfg.action_horizon, 4), cond, 0)
    with pytest.raises(TypeError, match="x: expected dtype torch.float32"):
        step(x.double(), cond, 0)
    blocks = fast.layers
    D, H, A, S = cfg.embed_dim, cfg.action_horizon, cfg.action_dim, 3
    args = dict(blocks=blocks, action_w=torch.randn(D, A), head_w=torch.randn(A, D),
                head_b=torch.zeros(A), noise_token=torch.zeros(S, D), action_pos=torch.zeros(H, D),
                norm_gain=torch.ones(D), c_skip=torch.ones(S), c_out=torch.ones(S),
                c_in=torch.ones(S), n_cond=3, eps=1e-6)
    assert mode.inference.native.DenoiserStep(**args)(x, cond, 2).shape == x.shape
    for change, match in ((dict(c_skip=torch.ones(S + 1)), "c_skip: dimension 0 must be 3"),
                          (dict(c_out=torch.tensor([1.0, float("nan"), 1.0])), "c_out: must be finite"),
                          (dict(noise_token=torch.zeros(S, D + 1)), "noise_token: dimension 1"),
                          (dict(head_w=torch.randn(A + 1, D)), "head_w: dimension 0 must be 3"),
                          (dict(blocks=[]), "at least one CachedBlock"),
                          (dict(n_cond=-1), "n_cond must be >= 0"),
                          (dict(eps=0.0), "eps must be positive")):
        with pytest.raises(ValueError, match=match):
            mode.inference.native.DenoiserStep(**{**args, **change})
    other = mode.compile_cached(mode.MoDE(tiny_config(n_layers=1, embed_dim=16, n_heads=2)).eval(),
                                steps=3, precision="float32").layers
    with pytest.raises(ValueError, match="every block must have dim 32"):
        mode.inference.native.DenoiserStep(**{**args, "blocks": blocks + other})
    kernel = mode.inference.native.DenoiserStep(**args)
    expected = kernel(x, cond, 1)
    del args, blocks, fast, other
    gc.collect()                            # the native step keeps its blocks alive
    assert torch.equal(kernel(x, cond, 1), expected)


@pytest.mark.parametrize("overrides", [dict(), dict(noise_conditioning="attention"),
                                       dict(n_obs_tokens=0)], ids=["mode", "no_token", "goal_only"])
def test_native_step_equals_its_composition_under_torch_compile(overrides):
    """Eager runs the one-call step; torch.compile traces the same step composed of the blocks'
    custom ops and PyTorch glue. Both must give D(x; sigma_i)."""
    cfg = tiny_config(n_layers=2, **overrides)
    model = trained_like(mode.MoDE(cfg))
    fast = mode.compile_cached(model, steps=4, precision="float32")
    torch._dynamo.reset()                   # one graph per step index; start from no graphs
    with torch.inference_mode():
        ct = fast.denoiser.cond_tokens(random_cond(cfg, 3))
        x = torch.randn(3, cfg.action_horizon, cfg.action_dim)
        traced = torch.compile(fast.denoiser, backend="eager", fullgraph=True)
        for step in range(4):
            torch.testing.assert_close(traced(x, ct, step), fast.denoiser(x, ct, step),
                                       rtol=1e-5, atol=1e-5)


def test_compiled_memory_is_close_to_the_expert_weights():
    cfg = mode.MoDEConfig.preset("small")
    model = mode.MoDE(cfg).eval()
    for dtype, size in (("float32", 4), ("bfloat16", 2), ("int8", 1)):
        fast = mode.compile_cached(model, dtype=dtype)
        expert_bytes = sum(b.moe.experts.w_in.numel() + b.moe.experts.w_out.numel()
                           for b in model.blocks) * size
        # Packed experts + packed attention (4D^2 next to 48D^2) + per-step folds + the step's
        # embedding, head and noise tokens, and no copy per step or expert pair: within the 1.1x
        # budget of the expert weights alone for fp32 and bf16 (1.091 and 1.099 measured on the
        # small preset). int8 measures 1.127: the fp32 folds, biases and row scales do not shrink.
        budget = 1.1 if dtype != "int8" else 1.15
        assert expert_bytes < fast.nbytes <= budget * expert_bytes
