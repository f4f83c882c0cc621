import json

import numpy as np
import pytest
import torch

import mode
from mode.nn.encoders import FiLMResNet, random_shift
from mode.data import collate
from mode.policy import CheckpointError
from policy_fixtures import TASKS, make_file, obs_batch, tiny_policy


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    path = make_file(tmp_path_factory.mktemp("data") / "demos.hdf5", n_per_task=6)
    return mode.DemoDataset(path, ["state"], chunk=5)


def test_policy_predicts_chunks_in_environment_units(dataset):
    policy = tiny_policy(dataset)
    obs = obs_batch(dataset, [0, 50, 100])
    noise = torch.randn(3, 5, 3)
    a = policy.predict_action_chunk(obs, noise=noise)
    b = policy.predict_action_chunk(obs, noise=noise)
    assert a.shape == (3, 5, 3) and torch.equal(a, b)
    # Un-normalised: the network's [-1, 1] output maps to the demonstrated range.
    raw = mode.sample(policy.model.eval(), policy.encode(obs), noise)
    torch.testing.assert_close(a, policy.stats.unnormalize_actions(raw))


def test_select_action_runs_the_chunk_then_replans(dataset):
    policy = tiny_policy(dataset)
    obs = obs_batch(dataset, [0])
    torch.manual_seed(3)
    chunk = policy.predict_action_chunk(obs)
    torch.manual_seed(3)
    policy.reset()
    got = [policy.select_action(obs) for _ in range(5)]
    torch.testing.assert_close(torch.stack(got, dim=1), chunk)
    assert len(policy._queue) == 0
    policy.select_action(obs)
    assert len(policy._queue) == 4


def test_save_and_load_give_bit_identical_actions(dataset, tmp_path):
    policy = tiny_policy(dataset)
    with torch.no_grad():
        for p in policy.parameters():
            p.add_(0.01 * torch.randn_like(p))
    policy.save_pretrained(tmp_path / "p")
    loaded = mode.MoDEPolicy.from_pretrained(tmp_path / "p")
    obs = obs_batch(dataset, [1, 2])
    noise = torch.randn(2, 5, 3)
    assert torch.equal(policy.predict_action_chunk(obs, noise), loaded.predict_action_chunk(obs, noise))
    assert sorted(p.name for p in (tmp_path / "p").iterdir()) == \
        ["config.json", "model.safetensors", "normalization.safetensors"]


def test_bad_checkpoints_give_clear_errors(dataset, tmp_path):
    policy = tiny_policy(dataset)
    policy.save_pretrained(tmp_path / "p")
    with pytest.raises(CheckpointError, match="missing config.json"):
        mode.MoDEPolicy.from_pretrained(tmp_path / "nothing")
    data = (tmp_path / "p" / "model.safetensors").read_bytes()
    (tmp_path / "p" / "model.safetensors").write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match="corrupt or truncated"):
        mode.MoDEPolicy.from_pretrained(tmp_path / "p")
    policy.save_pretrained(tmp_path / "p")
    cfg = json.loads((tmp_path / "p" / "config.json").read_text())
    cfg["model"]["embed_dim"] = 128
    (tmp_path / "p" / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(CheckpointError, match="do not match the config"):
        mode.MoDEPolicy.from_pretrained(tmp_path / "p")
    cfg["format_version"] = 99
    (tmp_path / "p" / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(CheckpointError, match="format_version 99"):
        mode.MoDEPolicy.from_pretrained(tmp_path / "p")
    (tmp_path / "p" / "config.json").write_text("{broken")
    with pytest.raises(CheckpointError, match="invalid JSON"):
        mode.MoDEPolicy.from_pretrained(tmp_path / "p")


def test_observation_validation(dataset):
    policy = tiny_policy(dataset)
    obs = obs_batch(dataset, [0, 1])
    cases = [
        ({k: v for k, v in obs.items() if k != "observation.state"}, "missing keys \\['observation.state'\\]"),
        ({**obs, "observation.images.wrist": torch.zeros(2, 3, 8, 8)}, "unknown keys"),
        ({**obs, "observation.state": torch.zeros(2, 5)}, "observation.state: expected shape \\[B, 6\\]"),
        ({**obs, "observation.state": torch.full((2, 6), float("nan"))}, "NaN"),
        ({**obs, "observation.state": np.full((2, 6), 1e300)}, "NaN or inf"),   # float64 -> inf
        ({**obs, "task": ["open the drawer"]}, "1 instructions for a batch of 2"),
        ({**obs, "task": "open the drawer"}, "some inputs are batched and some are not"),
        ({**obs, "task": [3, 4]}, "list of instruction strings"),
        ({**obs, "observation.state": "high"}, "observation.state: expected"),
        ({**obs, "task": ["fly to the moon"] * 2}, "was not seen in training"),
    ]
    for bad, match in cases:
        with pytest.raises(ValueError, match=match):
            policy.predict_action_chunk(bad)
    with pytest.raises(ValueError, match="action: contains NaN"):
        policy({**obs, "action": torch.full((2, 5, 3), float("nan"))})
    with pytest.raises(ValueError, match="expected float32"):          # training stays strict
        policy({**obs, "observation.state": obs["observation.state"].double(),
                "action": torch.zeros(2, 5, 3)})
    with pytest.raises(ValueError, match="needs normalisation statistics"):
        mode.MoDEPolicy(policy.config, None)
    stats = mode.NormStats(torch.zeros(3), torch.ones(3))
    with pytest.raises(ValueError, match="lack state 'state'"):
        mode.MoDEPolicy(policy.config, stats)


def test_image_policy_with_film_resnet(tmp_path):
    path = make_file(tmp_path / "img.hdf5", n_per_task=1, length=(6, 8), image_size=32)
    ds = mode.DemoDataset(path, ["state", "corner_image"], chunk=5)
    policy = tiny_policy(ds, cameras=["corner"], image_size=32)
    assert policy.config.model.n_obs_tokens == 2 and policy.config.model.obs_dim == 512
    batch = collate([ds[i] for i in range(4)], policy.config)
    assert batch["observation.images.corner"].shape == (4, 3, 32, 32)
    loss, _ = policy.train()(batch)
    loss.backward()
    assert policy.image_encoders["corner"].films[0].weight.grad.abs().sum() > 0
    obs = {k: v for k, v in batch.items() if not k.startswith("action")}
    assert policy.predict_action_chunk(obs).shape == (4, 5, 3)
    # Another size is fitted (mode.policy.processor); another channel count is refused.
    assert policy.predict_action_chunk(
        {**obs, "observation.images.corner": torch.zeros(4, 3, 16, 16)}).shape == (4, 5, 3)
    with pytest.raises(ValueError, match="observation.images.corner: expected shape"):
        policy.predict_action_chunk({**obs, "observation.images.corner": torch.zeros(4, 1, 32, 32)})


@pytest.mark.parametrize("depth", [18, 50])
def test_film_resnet_is_the_plain_resnet_at_init(depth):
    net = FiLMResNet(depth, goal_dim=7).eval()
    images = torch.rand(2, 3, 32, 32)
    out = net(images, torch.randn(2, 7))
    assert out.shape == (2, 512 if depth == 18 else 2048)
    torch.testing.assert_close(out, net(images, None))
    with torch.no_grad():
        net.films[1].bias.normal_()
    assert not torch.allclose(net(images, torch.randn(2, 7)), net(images, None))


def test_random_shift_is_a_translation():
    img = torch.arange(2 * 3 * 8 * 8, dtype=torch.float32).view(2, 3, 8, 8)
    out = random_shift(img, pad=2, generator=torch.Generator().manual_seed(0))
    assert out.shape == img.shape
    padded = torch.nn.functional.pad(img, (2, 2, 2, 2), mode="replicate")
    for b in range(2):
        assert any(torch.equal(out[b], padded[b, :, dy:dy + 8, dx:dx + 8])
                   for dy in range(5) for dx in range(5))
    assert torch.equal(random_shift(img, pad=0), img)


def test_compile_cached_policy_matches_the_policy(dataset):
    policy = tiny_policy(dataset).eval()
    with torch.no_grad():
        for p in policy.parameters():
            p.add_(0.05 * torch.randn_like(p))
    fast = mode.compile_cached(policy, precision="float32")
    obs = obs_batch(dataset, [3, 4, 5])
    noise = torch.randn(3, 5, 3)
    diff = (fast.predict_action_chunk(obs, noise) - policy.predict_action_chunk(obs, noise)).abs()
    assert diff.max() <= 1e-4 * (1 + policy.stats.action_max.abs().max())
    assert fast.select_action(obs).shape == (3, 3)


def test_n_samples_returns_the_medoid_of_the_chunks_each_noise_gives(dataset):
    """n_samples = 3: the chunk returned for an observation is the one of its three samples
    (noise rows 3b, 3b + 1, 3b + 2) with the least summed distance to the other two, in
    normalised units; PyTorch and compile_cached return the same one; refused with RTC."""
    policy = tiny_policy(dataset).eval()
    with torch.no_grad():
        for p in policy.parameters():
            p.add_(0.05 * torch.randn_like(p))
    obs = obs_batch(dataset, [3, 4])
    noise = torch.randn(6, 5, 3)
    single = policy.predict_action_chunk(obs_batch(dataset, [3, 3, 3, 4, 4, 4]), noise)
    norm = policy.stats.normalize_actions(single).reshape(2, 3, -1)
    for b in range(2):                                        # the medoid, by hand
        d = [sum(float((norm[b, i] - norm[b, j]).norm()) for j in range(3)) for i in range(3)]
        assert len(set(d)) == 3                               # no tie decides it
        best = int(np.argmin(d))
        policy.config.n_samples = 3
        got = policy.predict_action_chunk(obs, noise)
        torch.testing.assert_close(got[b], single[3 * b + best], rtol=1e-5, atol=1e-6)
        policy.config.n_samples = 1
    policy.config.n_samples = 3
    fast = mode.compile_cached(policy, precision="float32")
    diff = (fast.predict_action_chunk(obs, noise) - policy.predict_action_chunk(obs, noise)).abs()
    assert diff.max() <= 1e-4 * (1 + policy.stats.action_max.abs().max())
    assert policy.predict_action_chunk(obs).shape == (2, 5, 3)        # its own noise, 6 rows
    with pytest.raises(ValueError, match=r"n_samples=3 needs \[2 \* 3, chunk, action_dim\]"):
        policy.predict_action_chunk(obs, torch.randn(2, 5, 3))
    with pytest.raises(ValueError, match="n_samples=3 with real-time chunking"):
        policy.predict_action_chunk(obs, noise, inference_delay=1,
                                    prev_chunk_left_over=torch.zeros(2, 4, 3))
    policy.config.n_samples = 1
    with pytest.raises(ValueError, match="PolicyConfig.n_samples="):
        tiny_policy(dataset, n_samples=0)


def test_config_validation_names_the_field(dataset):
    with pytest.raises(ValueError, match="PolicyConfig.goal="):
        tiny_policy(dataset, goal="joystick")
    with pytest.raises(ValueError, match="PolicyConfig.n_action_steps="):
        tiny_policy(dataset, n_action_steps=7)
    cfg = tiny_policy(dataset).config.to_dict()
    cfg["model"]["obs_dim"] = 99
    with pytest.raises(ValueError, match="model.obs_dim=99 does not match"):
        mode.PolicyConfig.from_dict(cfg)
    with pytest.raises(ValueError, match="unknown goal encoder"):
        tiny_policy(dataset, goal_encoder="bert")
    assert set(TASKS) == set(tiny_policy(dataset).config.task_vocab)


def test_the_committed_version_1_policy_still_loads_and_acts_the_same():
    """python_tests/fixtures/policy_v1 was written by format version 1; it must keep loading
    and produce the actions recorded with it (regenerate only on a deliberate format change)."""
    from pathlib import Path

    from safetensors.torch import load_file
    here = Path(__file__).parents[1] / "fixtures" / "policy_v1"
    policy = mode.MoDEPolicy.from_pretrained(here)
    expected = load_file(str(here / "expected_actions.safetensors"))
    g = torch.Generator().manual_seed(1)
    obs = {"observation.state": torch.randn(2, 6, generator=g),
           "task": ["open the drawer", "push the red block"]}
    noise = torch.randn(2, 5, 3, generator=g)
    torch.testing.assert_close(noise, expected["noise"], rtol=0, atol=0)
    torch.testing.assert_close(policy.predict_action_chunk(obs, noise=noise), expected["actions"],
                               rtol=1e-5, atol=1e-5)
    fast = mode.compile_cached(policy, precision="float32")
    torch.testing.assert_close(fast.predict_action_chunk(obs, noise=noise), expected["actions"],
                               rtol=1e-4, atol=1e-4)


@pytest.mark.parametrize("compiled", [False, True])
def test_inference_takes_numpy_float64_and_unbatched_observations(dataset, compiled):
    """A simulator's observation (numpy, float64, no batch dimension, one instruction string)
    gives the actions of the equivalent float32 batch of one, unbatched."""
    policy = tiny_policy(dataset)
    agent = mode.compile_cached(policy, precision="float32") if compiled else policy
    obs = obs_batch(dataset, [0])
    raw = {"observation.state": obs["observation.state"][0].double().numpy(),
           "task": obs["task"][0]}
    noise = torch.randn(1, 5, 3)
    batched = agent.predict_action_chunk(obs, noise=noise)                  # [1, 5, 3]
    single = agent.predict_action_chunk(raw, noise=noise[0:1])              # [5, 3]
    assert single.shape == (5, 3) and single.dtype == torch.float32
    torch.testing.assert_close(single, batched[0], atol=1e-6, rtol=0)
    agent.reset()
    torch.manual_seed(3)
    a = agent.select_action(raw)
    assert a.shape == (3,)
    agent.reset()
    torch.manual_seed(3)
    assert torch.equal(agent.select_action(obs)[0], a)


@pytest.mark.parametrize("state_norm", ["mean_std", "min_max"])
def test_state_min_scale_floors_a_dimension_that_barely_moves(dataset, state_norm):
    """A state dimension with std (half-range) 1e-5 in the data: with the default floors a push
    of 1e-3 is 10 (20) units, with state_min_scale=0.01 it is 0.1 (the floor), and the other
    dimensions are untouched."""
    stats = mode.NormStats.compute(dataset, ["state"])
    stats.state_std["state"][0] = 1e-5
    stats.state_min["state"][0] = stats.state_mean["state"][0] - 1e-5
    stats.state_max["state"][0] = stats.state_mean["state"][0] + 1e-5
    x = stats.state_mean["state"].clone().unsqueeze(0)
    x[0, 0] += 1e-3
    centre = stats.state_affine("state", state_norm)[0][0]
    default = float(stats.normalize_state("state", x, norm=state_norm)[0, 0])
    floored = stats.normalize_state("state", x, norm=state_norm, min_scale=0.01)
    base = float(x[0, 0] - centre)
    assert default == pytest.approx(base / (1e-4 if state_norm == "mean_std" else 5e-5), rel=1e-3)
    assert float(floored[0, 0]) == pytest.approx(base / 0.01, rel=1e-3)
    rest = stats.normalize_state("state", x, norm=state_norm)[0, 1:]
    assert torch.equal(floored[0, 1:], rest)
    policy = tiny_policy(dataset, state_norm=state_norm, state_min_scale=0.01)
    policy.stats = stats
    got = policy._state({"observation.state": x}, "observation.state")
    assert torch.equal(got, floored)
    with pytest.raises(ValueError, match="state_min_scale=0.0: must be > 0"):
        tiny_policy(dataset, state_min_scale=0.0)


@pytest.mark.parametrize("compiled", [False, True])
def test_binary_actions_snap_to_the_nearer_end_and_leave_the_rest(dataset, compiled):
    torch.manual_seed(0)
    plain = tiny_policy(dataset).eval()
    snapped = tiny_policy(dataset, binary_actions=[2]).eval()
    snapped.load_state_dict(plain.state_dict())
    if compiled:
        plain, snapped = (mode.compile_cached(p, precision="float32") for p in (plain, snapped))
    obs = obs_batch(dataset, list(range(0, 120, 8)))
    noise = torch.randn(15, 5, 3)
    a, b = plain.predict_action_chunk(obs, noise), snapped.predict_action_chunk(obs, noise)
    stats = snapped.policy.stats if compiled else snapped.stats
    lo, hi = float(stats.action_min[2]), float(stats.action_max[2])
    expected = torch.where(a[..., 2] >= (lo + hi) / 2, torch.tensor(hi), torch.tensor(lo))
    assert torch.equal(b[..., 2], expected)
    assert {lo, hi} == set(b[..., 2].unique().tolist())    # both ends occur in these samples
    torch.testing.assert_close(b[..., :2], a[..., :2], rtol=0, atol=0)


@pytest.mark.parametrize("dims", [[3], [-1], [0, 0], [True], "2", [1.0]])
def test_binary_actions_are_validated(dataset, dims):
    with pytest.raises(ValueError, match=r"PolicyConfig.binary_actions=.*distinct action dim"):
        tiny_policy(dataset, binary_actions=dims)


def test_binary_actions_survive_save_and_load(dataset, tmp_path):
    policy = tiny_policy(dataset, binary_actions=[0, 2])
    policy.save_pretrained(tmp_path / "p")
    assert mode.MoDEPolicy.from_pretrained(tmp_path / "p").config.binary_actions == [0, 2]


def scripted(policy, chunks):
    """Make policy.predict_action_chunk return `chunks` in turn, recording each call's state."""
    calls = []

    def predict(obs, noise=None):
        calls.append(obs["observation.state"].clone())
        return chunks[len(calls) - 1]
    policy.predict_action_chunk = predict
    return calls


def gripper_chunk(values, batch=None):
    """[5, 3] (or [B, 5, 3]) actions whose last dimension takes `values`, the rest distinct."""
    c = torch.stack([torch.tensor([0.1 * i, -0.1 * i, v]) for i, v in enumerate(values)])
    return c if batch is None else c.expand(batch, -1, -1).clone()


@pytest.mark.parametrize("compiled", [False, True])
def test_replan_on_switch_replans_from_the_current_observation_when_the_gripper_switches(
        dataset, compiled):
    torch.manual_seed(0)
    policy = tiny_policy(dataset, replan_on_switch=[2], replan_switch_age=0)
    if compiled:
        policy = mode.compile_cached(policy, precision="float32")
    stats = policy.policy.stats if compiled else policy.stats
    lo, hi = float(stats.action_min[2]), float(stats.action_max[2])
    first = gripper_chunk([lo, lo, hi, hi, hi])          # a close decided two steps ahead
    second = gripper_chunk([lo, hi, hi, hi, hi])        # fresh: wait one step (then a stale close)
    third = gripper_chunk([hi, hi, lo, lo, lo])         # fresh: close now; then a stale open
    fourth = gripper_chunk([lo, lo, lo, lo, lo])
    calls = scripted(policy, [first, second, third, fourth])
    policy.reset()
    obs = [obs_batch(dataset, [i])["observation.state"][0] for i in range(8)]
    got, seams = [], []
    for i in range(7):
        got.append(policy.select_action({"observation.state": obs[i], "task": TASKS[0]}))
        seams.append(policy.seam)
    # A switch runs only as the first action of a chunk computed on the current observation.
    expected = [first[0], first[1], second[0], third[0], third[1], fourth[0], fourth[1]]
    for g, e in zip(got, expected):
        assert torch.equal(g, e)
    assert seams == [False, False, True, True, False, True, False]
    assert policy.switch_replans == 3 and len(calls) == 4
    # Each replan read the observation of its own step.
    assert [torch.equal(c, obs[i]) for c, i in zip(calls, (0, 2, 3, 5))] == [True] * 4
    policy.reset()
    assert policy.switch_replans == 0


def test_a_switch_within_replan_switch_age_runs_and_a_later_one_replans(dataset):
    policy = tiny_policy(dataset, replan_on_switch=[2], replan_switch_age=2)
    lo, hi = float(policy.stats.action_min[2]), float(policy.stats.action_max[2])
    first = gripper_chunk([lo, lo, hi, hi, lo])      # index 2 switches (runs), index 4 replans
    second = gripper_chunk([hi, lo, lo, lo, hi])     # index 1 switches (runs), index 4 replans
    third = gripper_chunk([hi, hi, hi, hi, hi])
    calls = scripted(policy, [first, second, third])
    obs = [obs_batch(dataset, [i])["observation.state"][0] for i in range(8)]
    got = [policy.select_action({"observation.state": obs[i], "task": TASKS[0]})
           for i in range(8)]
    expected = [*first[:4], *second[:4]]
    assert all(torch.equal(g, e) for g, e in zip(got, expected))
    assert policy.switch_replans == 1 and len(calls) == 2
    policy.select_action({"observation.state": obs[0], "task": TASKS[0]})
    assert policy.switch_replans == 2 and len(calls) == 3


def test_without_replan_on_switch_the_whole_chunk_runs(dataset):
    policy = tiny_policy(dataset)
    lo, hi = float(policy.stats.action_min[2]), float(policy.stats.action_max[2])
    chunk = gripper_chunk([lo, hi, lo, hi, lo])
    calls = scripted(policy, [chunk, chunk])
    obs = {"observation.state": obs_batch(dataset, [0])["observation.state"][0], "task": TASKS[0]}
    got = torch.stack([policy.select_action(obs) for _ in range(5)])
    assert torch.equal(got, chunk) and len(calls) == 1 and policy.switch_replans == 0


def test_replan_on_switch_in_one_sample_of_a_batch_replans_all(dataset):
    policy = tiny_policy(dataset, replan_on_switch=[2], replan_switch_age=0)
    lo, hi = float(policy.stats.action_min[2]), float(policy.stats.action_max[2])
    first = gripper_chunk([lo, lo, lo, lo, lo], batch=2)
    first[1, 1, 2] = hi                                   # sample 1 switches at step 1
    second = gripper_chunk([lo, lo, lo, lo, lo], batch=2)
    calls = scripted(policy, [first, second])
    obs = obs_batch(dataset, [0, 1])
    a0, a1 = policy.select_action(obs), policy.select_action(obs)
    assert torch.equal(a0, first[:, 0]) and torch.equal(a1, second[:, 0]) and len(calls) == 2


def test_replan_on_switch_is_validated_saved_and_refused_by_async_policy(dataset, tmp_path):
    for dims in ([3], [-1], [2, 2], [True]):
        with pytest.raises(ValueError, match=r"PolicyConfig.replan_on_switch=.*distinct"):
            tiny_policy(dataset, replan_on_switch=dims)
    for age in (5, -1, True):
        with pytest.raises(ValueError, match=r"PolicyConfig.replan_switch_age="):
            tiny_policy(dataset, replan_on_switch=[2], replan_switch_age=age)
    policy = tiny_policy(dataset, replan_on_switch=[2], replan_switch_age=3)
    policy.save_pretrained(tmp_path / "p")
    loaded = mode.MoDEPolicy.from_pretrained(tmp_path / "p")
    assert loaded.config.replan_on_switch == [2] and loaded.replan_dims == (2,)
    assert loaded.switch_age == 3
    with pytest.raises(ValueError, match="replan_on_switch=.*synchronous action queue"):
        mode.AsyncPolicy(loaded)


def test_action_midpoint_by_hand_for_one_dataset_and_a_mixture():
    one = mode.NormStats(torch.tensor([-1.0, 0.0, 2.0]), torch.tensor([1.0, 4.0, 3.0]))
    assert one.action_midpoint().tolist() == [0.0, 2.0, 2.5]
    mix = mode.NormStats.stack([one, mode.NormStats(torch.tensor([0.0, -2.0]),
                                                     torch.tensor([2.0, 0.0]))])
    assert mix.action_midpoint(1).tolist() == [1.0, -1.0, 0.0]     # padded with [-1, 1]
    assert mix.action_midpoint(torch.tensor([1, 0])).tolist() == [[1.0, -1.0, 0.0],
                                                                 [0.0, 2.0, 2.5]]


def test_from_pretrained_takes_other_inference_settings_and_only_those(dataset, tmp_path):
    policy = tiny_policy(dataset)
    policy.save_pretrained(tmp_path / "p")
    loaded = mode.MoDEPolicy.from_pretrained(tmp_path / "p", n_action_steps=2,
                                             replan_on_switch=[2], steps=4)
    assert (loaded.n_action_steps, loaded.replan_dims, loaded.config.steps) == (2, (2,), 4)
    assert all(torch.equal(a, b) for a, b in zip(policy.state_dict().values(),
                                                 loaded.state_dict().values()))
    with pytest.raises(ValueError, match=r"\['embed_dim'\] are not inference settings"):
        mode.MoDEPolicy.from_pretrained(tmp_path / "p", embed_dim=8)
    with pytest.raises(ValueError, match="PolicyConfig.replan_switch_age=9"):
        mode.MoDEPolicy.from_pretrained(tmp_path / "p", replan_switch_age=9)
