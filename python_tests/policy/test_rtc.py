"""Real-time chunking by inpainting (mode.diffusion.rtc): prefix weights computed by hand, a new
chunk that continues the previous one's remaining actions, the cached path equal to PyTorch with
a prefix, routes unchanged by it, and the arguments LeRobot's rollout binds."""

import inspect

import pytest
import torch

import mode
from mode.diffusion import make_inpaint, prefix_weights
from policy_fixtures import make_file, obs_batch, spread, tiny_policy


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    path = make_file(tmp_path_factory.mktemp("data") / "demos.hdf5", n_per_task=4)
    return mode.DemoDataset(path, ["state"], chunk=5)


def test_prefix_weights_by_hand():
    assert prefix_weights("hard", 2, 5, 6).tolist() == [1, 1, 0, 0, 0, 0]
    assert prefix_weights("ones", 2, 4, 6).tolist() == [1, 1, 1, 1, 0, 0]
    # linear: 1 for the delay, then linspace(1, 0, ramp + 2)[1:-1] over [delay, horizon).
    torch.testing.assert_close(prefix_weights("linear", 1, 4, 6),
                               torch.tensor([1, 0.75, 0.5, 0.25, 0, 0], dtype=torch.float64))
    u = torch.tensor([0.75, 0.5, 0.25], dtype=torch.float64)
    torch.testing.assert_close(prefix_weights("exp", 1, 4, 6)[1:4],
                               u * torch.expm1(u) / (torch.e - 1))
    assert prefix_weights("hard", 0, 5, 5).sum() == 0
    with pytest.raises(ValueError, match="rtc schedule 'soft'"):
        prefix_weights("soft", 1, 2, 3)


def test_inpaint_pins_the_prefix_at_every_noise_level():
    prev, noise = torch.randn(2, 3, 4), torch.randn(2, 5, 4)
    ip = make_inpaint(prev, 2, 5, noise)
    x = torch.randn(2, 5, 4)
    at = ip.apply(x, 7.0)
    torch.testing.assert_close(at[:, :2], prev[:, :2] + 7.0 * noise[:, :2])
    assert torch.equal(at[:, 2:], x[:, 2:])
    assert torch.equal(ip.apply(x, 0.0)[:, :2], prev[:, :2])
    with pytest.raises(ValueError, match=r"inference_delay=4: must be in \[0, 3\]"):
        make_inpaint(prev, 4, 5, noise)
    with pytest.raises(ValueError, match="6 actions for a chunk of 5"):
        make_inpaint(torch.randn(2, 6, 4), 1, 5, noise)


def test_a_new_chunk_continues_the_previous_one(dataset):
    policy = spread(tiny_policy(dataset))
    obs = obs_batch(dataset, [0, 40])
    first = policy.predict_action_chunk(obs, noise=torch.randn(2, 5, 3))
    # Two actions of the first chunk were executed; the robot executes two more while the next
    # chunk is computed (delay 2): the next chunk starts with those two, exactly.
    left = first[:, 2:]
    noise = torch.randn(2, 5, 3)
    plain = policy.predict_action_chunk(obs, noise=noise)
    nxt = policy.predict_action_chunk(obs, noise=noise, inference_delay=2,
                                      prev_chunk_left_over=left)
    torch.testing.assert_close(nxt[:, :2], left[:, :2], atol=1e-5, rtol=0)
    assert not torch.allclose(plain[:, :2], left[:, :2], atol=1e-3)    # it was not by chance
    assert (nxt[:, 2:] - plain[:, 2:]).abs().max() > 1e-4               # the rest follows it
    # Delay 0 with nothing pinned (hard schedule) is plain sampling, bit for bit.
    assert torch.equal(policy.predict_action_chunk(obs, noise=noise, inference_delay=0,
                                                   prev_chunk_left_over=left), plain)
    # An unbatched leftover serves every sample; an unbatched observation works too.
    one = policy.predict_action_chunk({k: (v[0] if torch.is_tensor(v) else v[0])
                                       for k, v in obs.items()}, noise=noise[:1],
                                      inference_delay=1, prev_chunk_left_over=left[0])
    torch.testing.assert_close(one[:1], left[0, :1], atol=1e-5, rtol=0)


def test_cached_path_equals_pytorch_with_a_prefix_and_keeps_the_routes(dataset):
    policy = spread(tiny_policy(dataset))
    obs = obs_batch(dataset, [3, 60, 90])
    left = torch.randn(3, 4, 3) * 0.3
    noise = torch.randn(3, 5, 3)
    fast = mode.compile_cached(policy, precision="float32")
    for schedule in ("hard", "linear"):
        policy.config.rtc_schedule = schedule
        ref = policy.predict_action_chunk(obs, noise=noise, inference_delay=2,
                                          prev_chunk_left_over=left)
        got = fast.predict_action_chunk(obs, noise=noise, inference_delay=2,
                                        prev_chunk_left_over=left)
        torch.testing.assert_close(got, ref, atol=1e-4, rtol=1e-4)
    policy.config.rtc_schedule = "hard"
    # Noise-only routing: the experts of a step do not depend on a pinned prefix.
    cond = policy.encode(obs)
    x = torch.randn(3, 5, 3)
    pinned = make_inpaint(policy.stats.normalize_actions(left), 2, 5, noise).apply(x, 2.0)
    sigma = torch.full((3,), 2.0)
    _, plain = policy.edm.denoise(policy.model, x, sigma, cond)
    _, with_prefix = policy.edm.denoise(policy.model, pinned, sigma, cond)
    for a, b in zip(plain.routing, with_prefix.routing):
        assert torch.equal(a.ids, b.ids) and torch.equal(a.weights, b.weights)


def test_rtc_arguments_are_checked(dataset):
    policy = tiny_policy(dataset).eval()
    obs = obs_batch(dataset, [0, 1])
    with pytest.raises(ValueError, match="inference_delay=2 needs prev_chunk_left_over"):
        policy.predict_action_chunk(obs, inference_delay=2)
    with pytest.raises(ValueError, match="inference_delay=-1"):
        policy.predict_action_chunk(obs, inference_delay=-1, prev_chunk_left_over=torch.zeros(2, 3, 3))
    with pytest.raises(ValueError, match="prev_chunk_left_over: contains NaN"):
        policy.predict_action_chunk(obs, inference_delay=1,
                                    prev_chunk_left_over=torch.full((2, 3, 3), float("nan")))
    with pytest.raises(ValueError, match=r"prev_chunk_left_over: expected \[B, T_prev, 3\]"):
        policy.predict_action_chunk(obs, inference_delay=1, prev_chunk_left_over=torch.zeros(2, 3, 5))
    with pytest.raises(ValueError, match="rtc_schedule"):
        tiny_policy(dataset, rtc_schedule="soft")


def test_the_signature_lerobot_binds():
    """LeRobot's rollout checks inspect.signature(predict_action_chunk).bind(obj,
    inference_delay=0, prev_chunk_left_over=None) and supports_rtc()."""
    for cls in (mode.MoDEPolicy, mode.CachedPolicy):
        inspect.signature(cls.predict_action_chunk).bind(object(), {}, inference_delay=0,
                                                         prev_chunk_left_over=None)
    assert mode.MoDEPolicy.supports_rtc(None) and mode.CachedPolicy.supports_rtc(None)
