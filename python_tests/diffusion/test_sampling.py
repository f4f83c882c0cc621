import math

import pytest
import torch

import mode
from mode.diffusion import ddim, get_sigmas
from conftest import random_cond, tiny_config


def test_schedules():
    s = get_sigmas("exponential", 10, 1e-3, 80.0)
    assert len(s) == 11 and s[-1] == 0
    torch.testing.assert_close(s[:-1], torch.exp(torch.linspace(math.log(80), math.log(1e-3), 10,
                                                                dtype=torch.float64)))
    k = get_sigmas("karras", 5, 0.002, 80.0)
    i = torch.arange(5, dtype=torch.float64)
    expected = (80 ** (1 / 7) + i / 4 * (0.002 ** (1 / 7) - 80 ** (1 / 7))) ** 7
    torch.testing.assert_close(k[:-1], expected)
    lin = get_sigmas("linear", 3, 1.0, 5.0)
    assert lin.tolist() == [5.0, 3.0, 1.0, 0.0]
    assert get_sigmas("exponential", 1).tolist() == [80.0, 0.0]
    for sched in ("exponential", "karras", "linear"):
        ss = get_sigmas(sched, 7)
        assert (ss[1:] < ss[:-1]).all()
    with pytest.raises(ValueError, match="schedule"):
        get_sigmas("cosine", 10)
    with pytest.raises(ValueError, match="steps"):
        get_sigmas("exponential", 0)


def gmm_denoiser(w, mu, sd):
    """E[a | x] for a ~ sum_j w_j N(mu_j, sd_j^2) and x = a + sigma n: the ideal denoiser."""
    w, mu, sd = (torch.tensor(v, dtype=torch.float64) for v in (w, mu, sd))

    def denoise(x, sigma):
        s2 = sigma.view(-1, 1, 1, 1) ** 2
        var = sd ** 2 + s2
        logp = torch.log(w) - 0.5 * torch.log(var) - 0.5 * (x.unsqueeze(-1) - mu) ** 2 / var
        r = torch.softmax(logp, dim=-1)
        post_mean = mu + sd ** 2 / var * (x.unsqueeze(-1) - mu)
        return (r * post_mean).sum(-1)

    return denoise


# 200 steps make the first-order discretisation error small next to the tolerances; the prior
# N(0, 80^2) ignores the data mean 1.1 (0.014 prior std), which moves the mode split by ~0.005.
@pytest.mark.parametrize("schedule, steps", [("karras", 200), ("exponential", 200)])
def test_ddim_reproduces_a_gaussian_mixture(schedule, steps):
    w, mu, sd = (0.3, 0.7), (-1.0, 2.0), (0.2, 0.3)
    n = 40_000
    x = torch.randn(n, 1, 1, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    sigmas = get_sigmas(schedule, steps, 1e-3, 80.0)
    a = ddim(gmm_denoiser(w, mu, sd), x * 80.0, sigmas).flatten()
    mean = sum(wi * m for wi, m in zip(w, mu))
    var = sum(wi * (s ** 2 + m ** 2) for wi, m, s in zip(w, mu, sd)) - mean ** 2
    assert float(a.mean()) == pytest.approx(mean, abs=0.05)
    assert float(a.var()) == pytest.approx(var, rel=0.03)
    left, right = a[a < 0.5], a[a >= 0.5]
    assert float(len(left) / n) == pytest.approx(0.3, abs=0.015)
    assert float(left.mean()) == pytest.approx(-1.0, abs=0.02)
    assert float(right.mean()) == pytest.approx(2.0, abs=0.02)
    assert float(left.std()) == pytest.approx(0.2, rel=0.05)
    assert float(right.std()) == pytest.approx(0.3, rel=0.05)


def test_mode_sampling_is_deterministic_for_a_given_noise():
    cfg = tiny_config()
    model = mode.MoDE(cfg).eval()
    cond = random_cond(cfg, 4)
    noise = torch.randn(4, cfg.action_horizon, cfg.action_dim)
    a = mode.sample(model, cond, noise)
    b = mode.sample(model, cond, noise.clone())
    assert torch.equal(a, b)
    c = mode.sample(model, cond, torch.randn_like(noise))
    assert not torch.allclose(a, c)
    # Batch independence: sample 0 alone equals sample 0 of the batch.
    single = mode.sample(model, {k: v[:1] for k, v in cond.items()}, noise[:1])
    torch.testing.assert_close(single, a[:1], atol=1e-5, rtol=1e-5)


def test_small_mode_learns_a_bimodal_2d_toy():
    """A few hundred CPU steps on a 2-D two-mode action distribution; samples cover both modes."""
    torch.manual_seed(0)
    cfg = tiny_config(embed_dim=64, n_layers=2, n_heads=4, action_dim=2, action_horizon=1,
                      goal_dim=2, n_obs_tokens=0, attn_dropout=0.0, resid_dropout=0.0,
                      mlp_dropout=0.0)
    model = mode.MoDE(cfg)
    edm = mode.EDM.for_model(model)
    opt = torch.optim.AdamW(model.parameters(), lr=2e-3, betas=(0.9, 0.95), weight_decay=0.0)
    centres = torch.tensor([[-0.6, -0.6], [0.6, 0.6]])
    g = torch.Generator().manual_seed(0)
    B = 256
    cond = {"goal": torch.zeros(B, 2)}
    model.train()
    for _ in range(400):
        a = centres[torch.randint(0, 2, (B,), generator=g)] + 0.05 * torch.randn(B, 2, generator=g)
        loss, _ = edm.loss(model, a.unsqueeze(1), cond, generator=g)
        opt.zero_grad()
        loss.backward()
        opt.step()
    model.eval()
    n = 1000
    out = mode.sample(model, {"goal": torch.zeros(n, 2)}, torch.randn(n, 1, 2, generator=g)).squeeze(1)
    dist = torch.cdist(out, centres)                              # [n, 2]
    near = dist.min(dim=1).values < 0.25
    nearest = dist.argmin(dim=1)
    assert float(near.float().mean()) > 0.8
    for m in range(2):
        assert 0.3 < float((nearest[near] == m).float().mean()) < 0.7


@pytest.mark.parametrize("path", ["reference", "compiled"])
def test_non_finite_conditioning_is_refused_naming_key_and_batch_index(path):
    cfg = tiny_config()
    model = mode.MoDE(cfg).eval()
    fast = mode.compile_cached(model, precision="float32")
    run = (lambda c, n: mode.sample(model, c, n)) if path == "reference" else fast.sample
    noise = torch.randn(4, cfg.action_horizon, cfg.action_dim)
    clean = random_cond(cfg, 4)
    expected = run(clean, noise)
    for key, index, value in (("goal", 2, float("nan")), ("obs", 1, float("inf"))):
        cond = {k: v.clone() for k, v in clean.items()}
        cond[key][index].view(-1)[0] = value
        with pytest.raises(ValueError, match=rf"cond\['{key}'\]: contains NaN or inf at batch "
                                             rf"index {index}"):
            run(cond, noise)
    assert torch.equal(run(clean, noise), expected)        # finite inputs: unchanged results


@pytest.mark.parametrize("path", ["reference", "compiled"])
def test_non_finite_actions_are_never_returned(path):
    cfg = tiny_config()
    model = mode.MoDE(cfg).eval()
    with torch.no_grad():                                  # a corrupt weight in every expert
        model.blocks[0].moe.experts.w_out[:, 0, 0] = float("nan")
    run = (lambda c, n: mode.sample(model, c, n)) if path == "reference" else \
        mode.compile_cached(model, precision="float32").sample
    if path == "compiled":                                 # constants are checked when packed
        bad = mode.MoDE(cfg).eval()
        with torch.no_grad():
            bad.head.bias[0] = float("nan")
        with pytest.raises(ValueError, match="head_b: must be finite"):
            mode.compile_cached(bad, precision="float32")
    with pytest.raises(FloatingPointError, match="NaN or inf actions at batch index"):
        run(random_cond(cfg, 2), torch.randn(2, cfg.action_horizon, cfg.action_dim))


def test_medoid_picks_the_sample_nearest_the_others_by_hand():
    """Three one-number chunks 0, 1 and 10: summed distances 11, 10 and 19, so 1 is the
    medoid (the mean, 3.67, is none of them); a tie goes to the first; the shape is checked."""
    from mode.diffusion import medoid
    chunks = torch.tensor([0.0, 1.0, 10.0]).reshape(1, 3, 1, 1)
    assert medoid(chunks).item() == 1.0
    two = torch.stack([chunks[0], torch.tensor([5.0, -5.0, 4.0]).reshape(3, 1, 1)])
    assert medoid(two).flatten().tolist() == [1.0, 4.0]       # per batch row: 1, and 4 (sums 11, 19, 10)
    assert medoid(torch.tensor([2.0, 7.0]).reshape(1, 2, 1, 1)).item() == 2.0    # tie: first
    with pytest.raises(ValueError, match="expected \\[B, N, chunk, action_dim\\]"):
        medoid(torch.zeros(3, 1, 1))

