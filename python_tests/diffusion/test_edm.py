import math

import pytest
import torch

import mode
from conftest import random_cond, tiny_config


def test_scalings_match_edm():
    edm = mode.EDM()
    s = torch.tensor([0.01, 0.5, 3.0, 80.0], dtype=torch.float64)
    c_skip, c_out, c_in, c_noise = edm.scalings(s)
    torch.testing.assert_close(c_skip, 0.25 / (s ** 2 + 0.25))
    torch.testing.assert_close(c_out, s * 0.5 / (s ** 2 + 0.25).sqrt())
    torch.testing.assert_close(c_in, 1 / (s ** 2 + 0.25).sqrt())
    torch.testing.assert_close(c_noise, s.log() / 4)
    # At sigma = sigma_data the skip and output weights balance: c_skip = 1/2, c_out = sd / sqrt 2.
    c_skip, c_out, c_in, _ = edm.scalings(torch.tensor(0.5, dtype=torch.float64))
    assert float(c_skip) == pytest.approx(0.5)
    assert float(c_out) == pytest.approx(0.5 / math.sqrt(2))


def test_denoiser_tends_to_identity_as_sigma_vanishes():
    cfg = tiny_config()
    model = mode.MoDE(cfg).eval()
    edm = mode.EDM.for_model(model)
    x = torch.randn(2, cfg.action_horizon, cfg.action_dim, dtype=torch.float64)
    cond = {k: v.double() for k, v in random_cond(cfg, 2).items()}
    model.double()
    with torch.no_grad():
        errs = [float((edm.denoise(model, x, torch.full((2,), s, dtype=torch.float64), cond)[0]
                       - x).abs().max()) for s in (1e-2, 1e-4, 1e-6)]
    assert errs[0] > errs[1] > errs[2] and errs[2] < 1e-5


class OracleNet(torch.nn.Module):
    """Knows the clean actions: from its scaled input c_in x and c_noise = ln(sigma) / 4 it
    recovers x and outputs the EDM target (a - c_skip x) / c_out, times `scale`."""

    def __init__(self, actions, scale=1.0):
        super().__init__()
        self.actions, self.scale, self.edm = actions, scale, mode.EDM()

    def forward(self, x_in, c_noise, cond, generator=None):
        from mode.nn.denoiser import DenoiserOutput
        sigma = (4 * c_noise.double()).exp()
        c_skip, c_out, c_in, _ = (c.view(-1, 1, 1) for c in self.edm.scalings(sigma))
        x = x_in.double() / c_in
        out = (self.actions.double() - c_skip * x) / c_out
        return DenoiserOutput(self.scale * out, torch.zeros(()), [])


def test_loss_is_zero_for_a_network_that_outputs_the_target():
    """edm.loss regresses (a - c_skip x) / c_out: a network that outputs exactly that has loss 0
    (to float rounding), its denoiser returns the clean actions, and a wrong one does not."""
    edm = mode.EDM()
    a = torch.rand(256, 10, 4, dtype=torch.float64) * 2 - 1
    g = torch.Generator().manual_seed(0)
    loss, info = edm.loss(OracleNet(a), a, {}, generator=g)
    assert float(loss) < 1e-10 and float(info["mse"]) < 1e-10
    assert float(info["sigma"].max()) > 5 and float(info["sigma"].min()) < 0.05   # wide sigmas
    wrong, _ = edm.loss(OracleNet(a, scale=1.01), a, {}, generator=torch.Generator().manual_seed(0))
    assert float(wrong) > 1e-5
    sigma = torch.full((256,), 3.0, dtype=torch.float64)
    x = a + 3.0 * torch.randn(a.shape, generator=g, dtype=torch.float64)
    denoised, _ = edm.denoise(OracleNet(a), x, sigma, {})
    torch.testing.assert_close(denoised, a)


def test_loss_is_the_mse_to_the_target_plus_weighted_balance_loss():
    cfg = tiny_config(attn_dropout=0.0, resid_dropout=0.0, mlp_dropout=0.0, lb_weight=0.25)
    model = mode.MoDE(cfg).train()
    edm = mode.EDM.for_model(model)
    a = torch.randn(4, cfg.action_horizon, cfg.action_dim)
    cond = random_cond(cfg, 4)
    loss, info = edm.loss(model, a, cond, generator=torch.Generator().manual_seed(5))
    # Recompute by hand with the same random stream.
    g = torch.Generator().manual_seed(5)
    sigma = edm.sample_sigma(4, g).view(-1, 1, 1)
    x = a + sigma * torch.randn(a.shape, generator=g)
    c_skip, c_out, c_in, c_noise = edm.scalings(sigma)
    out = model(c_in * x, c_noise.view(-1), cond, generator=g)
    mse = ((out.out - (a - c_skip * x) / c_out) ** 2).mean()
    torch.testing.assert_close(loss, mse + 0.25 * out.lb_loss)
    torch.testing.assert_close(info["mse"], mse)
    # A mask drops padded steps from the mean.
    mask = torch.zeros(4, cfg.action_horizon)
    mask[:, :2] = 1
    loss_m, info_m = edm.loss(model, a, cond, mask=mask, generator=torch.Generator().manual_seed(5))
    err = ((out.out - (a - c_skip * x) / c_out) ** 2).mean(-1)
    torch.testing.assert_close(info_m["mse"], err[:, :2].mean())
    with pytest.raises(ValueError, match="mask: expected shape"):
        edm.loss(model, a, cond, mask=torch.ones(4, 3))


def test_loglogistic_training_density():
    edm = mode.EDM()
    s = edm.sample_sigma(400_000, torch.Generator().manual_seed(0)).double()
    assert s.min() >= 1e-3 and s.max() <= 80.0
    assert float(s.median()) == pytest.approx(0.5, rel=0.01)
    assert float((s > 10).double().mean()) == pytest.approx(0.0025, abs=0.0004)
    # ln sigma is logistic(ln 0.5, 0.5): its quartiles sit at loc +- scale * ln 3.
    q = torch.quantile(s.log()[:100_000], torch.tensor([0.25, 0.75], dtype=torch.float64))
    torch.testing.assert_close(q, torch.tensor([math.log(0.5) - 0.5 * math.log(3),
                                                math.log(0.5) + 0.5 * math.log(3)],
                                               dtype=torch.float64), atol=0.01, rtol=0)


def test_lognormal_and_loguniform_options():
    g = torch.Generator().manual_seed(0)
    s = mode.EDM(density="lognormal").sample_sigma(200_000, g).double().log()
    assert float(s.mean()) == pytest.approx(-1.2, abs=0.01)
    assert float(s.std()) == pytest.approx(1.2, abs=0.01)
    u = mode.EDM(density="loguniform", sigma_min=0.01, sigma_max=100.0).sample_sigma(200_000, g)
    logs = u.double().log10()
    assert logs.min() >= -2 - 1e-6 and logs.max() <= 2 + 1e-6
    assert float((logs < 0).double().mean()) == pytest.approx(0.5, abs=0.005)
    with pytest.raises(ValueError, match="density"):
        mode.EDM(density="cosine")
    with pytest.raises(ValueError, match="sigma_min"):
        mode.EDM(sigma_min=2.0, sigma_max=1.0)
