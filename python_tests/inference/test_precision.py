"""compile_cached(precision="auto"): the fastest compute within the tolerance of float32 on the
probe, the deviation it reports measured as documented, the fallback to float32, certify on the
first real chunk, and the one-knob rule."""

import pytest
import torch

import mode
from conftest import random_cond, tiny_config
from mode.inference import native
from mode.inference.precision import (TOLERANCE, candidates, deviation, probe_conditioning,
                                      probe_noise, reference)
from policy_fixtures import make_file, tiny_policy


def spread(model, seed=0):
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in model.parameters():
            p.add_(0.05 * torch.randn(p.shape, generator=g))
    return model.eval()


@pytest.fixture(scope="module")
def model():
    return spread(mode.MoDE(tiny_config(n_layers=2, embed_dim=64)))


def test_auto_takes_the_fastest_precision_within_the_tolerance(model):
    fast = mode.compile_cached(model)
    order = candidates()
    assert order[-1] == "float32" and fast.choice.precision == order[0]
    assert fast.compute == fast.weights == fast.choice.precision
    assert list(fast.choice.tried) == [order[0]]              # the first one qualified
    assert fast.choice.deviation <= TOLERANCE
    assert f"auto: precision={fast.choice.precision!r}" in repr(fast)
    # The reported deviation is the documented one: max |a - a_fp32| on the probe, normalised.
    cond = probe_conditioning(model.cfg)
    noise = probe_noise(model.cfg, 8)
    ref = mode.sample(model, cond, noise)
    assert fast.choice.deviation == pytest.approx(deviation(fast.sample(cond, noise), ref),
                                                  abs=1e-7)


def test_auto_falls_back_to_float32_when_nothing_faster_is_close_enough(model):
    fast = mode.compile_cached(model, tolerance=1e-12)
    assert fast.choice.precision == "float32" and list(fast.choice.tried) == candidates()
    cond = random_cond(model.cfg, 2)
    noise = torch.randn(2, model.cfg.action_horizon, model.cfg.action_dim)
    assert (fast.sample(cond, noise) - mode.sample(model, cond, noise)).abs().max() <= 1e-4


def test_at_the_generic_level_only_float32_is_tried(model):
    native.set_kernel_isa("generic")
    try:
        assert candidates() == ["float32"]
        assert mode.compile_cached(model).choice.precision == "float32"
    finally:
        native.set_kernel_isa("auto")


def test_one_knob(model):
    with pytest.raises(ValueError, match="precision is the one knob"):
        mode.compile_cached(model, precision="int8", compute="int8")
    with pytest.raises(ValueError, match="precision='fp8'"):
        mode.compile_cached(model, precision="fp8")
    with pytest.raises(ValueError, match="tolerance=0"):
        mode.compile_cached(model, tolerance=0)
    with pytest.raises(ValueError, match="chooses among the native kernels"):
        mode.compile_cached(model, precision="auto", backend="torch")
    assert mode.compile_cached(model, precision="bfloat16").compute == "bfloat16"
    assert mode.compile_cached(model, weights="int8").compute == "float32"   # an override
    assert mode.compile_cached(model, backend="torch").weights == "float32"


def test_certify_checks_the_first_real_chunk(tmp_path):
    ds = mode.DemoDataset(make_file(tmp_path / "d.hdf5", n_per_task=2), ["state"], chunk=5)
    policy = tiny_policy(ds)
    spread(policy.model)
    obs = {"observation.state": torch.zeros(2, 6), "task": sorted(policy.config.task_vocab)[:2]}
    noise = torch.randn(2, 5, 3)
    strict = mode.compile_cached(policy, precision="int8", certify=True, tolerance=1e-9)
    with pytest.raises(ValueError, match=r"certify=True\): compute='int8' deviates from float32"):
        strict.predict_action_chunk(obs, noise=noise)
    fast = mode.compile_cached(policy, precision="int8", certify=True)
    a = fast.predict_action_chunk(obs, noise=noise)
    assert fast.fast.certify_pending is False and 0 < fast.fast.certified <= TOLERANCE
    # The certified deviation is that of this observation's chunk against float32.
    raw = reference(policy.model, fast.fast.schedule, policy.encode(obs), noise)
    assert fast.fast.certified == pytest.approx(
        deviation(policy.stats.normalize_actions(a), raw), abs=1e-5)
    assert torch.equal(fast.predict_action_chunk(obs, noise=noise), a)     # once only


def test_a_policy_is_probed_with_its_own_inputs(tmp_path):
    ds = mode.DemoDataset(make_file(tmp_path / "d.hdf5", n_per_task=2), ["state"], chunk=5)
    policy = tiny_policy(ds).eval()
    a, b = policy.probe_conditioning(), policy.probe_conditioning()
    assert torch.equal(a["goal"], b["goal"]) and torch.equal(a["obs"], b["obs"])
    # Normalised states of a probe drawn from the statistics are standard normal-like.
    assert a["obs"].shape == (8, 1, 6) and 0.2 < float(a["obs"].std()) < 3
    table = policy.task_table.table.weight
    assert all(any(torch.equal(g, row) for row in table) for g in a["goal"])  # its own tasks
    fast = mode.compile_cached(policy)
    assert fast.fast.choice is not None and "auto:" in repr(fast)
