import json

import pytest

import mode
from conftest import tiny_config


@pytest.mark.parametrize("overrides, field", [
    (dict(top_k=5, n_experts=4), "top_k"),
    (dict(embed_dim=30, n_heads=4), "embed_dim"),
    (dict(routing="content"), "routing"),
    (dict(noise_conditioning="adaln"), "noise_conditioning"),
    (dict(n_layers=0), "n_layers"),
    (dict(attn_dropout=1.5), "attn_dropout"),
    (dict(lb_weight=float("nan")), "lb_weight"),
    (dict(shared_expert=True, top_k=1), "top_k"),
    (dict(shared_expert=True, n_experts=1, top_k=1), "n_experts"),
    (dict(embed_dim=2.5), "embed_dim"),
    (dict(n_heads=True), "n_heads"),
])
def test_bad_values_name_the_field(overrides, field):
    with pytest.raises(ValueError, match=rf"MoDEConfig\.{field}="):
        tiny_config(**overrides)


def test_unknown_field_is_rejected():
    with pytest.raises(ValueError, match="unknown field.*n_expert"):
        mode.MoDEConfig.from_dict({"n_expert": 4})
    with pytest.raises(ValueError, match="unknown preset"):
        mode.MoDEConfig.preset("huge")


def test_presets_and_overrides():
    paper = mode.MoDEConfig.preset("paper")
    assert (paper.embed_dim, paper.n_layers, paper.n_heads, paper.n_experts, paper.top_k) == \
        (1024, 8, 8, 4, 2)
    assert (paper.action_horizon, paper.action_dim, paper.goal_dim, paper.obs_dim,
            paper.n_obs_tokens) == (10, 7, 512, 512, 2)
    assert paper.n_tokens == 14
    small = mode.MoDEConfig.preset("small", action_dim=4)
    assert (small.embed_dim, small.n_layers, small.n_heads, small.action_dim) == (256, 4, 4, 4)
    with pytest.raises(ValueError, match="MoDEConfig.top_k="):
        mode.MoDEConfig.preset("small", top_k=9)


def test_json_round_trip(tmp_path):
    cfg = tiny_config(routing="token", shared_expert=True, noise_conditioning="film",
                      lb_weight=0.1, block_style="authors")
    assert mode.MoDEConfig.from_json(cfg.to_json()) == cfg
    path = tmp_path / "config.json"
    cfg.to_json(path)
    assert mode.MoDEConfig.from_json(path) == cfg
    assert json.loads(path.read_text())["routing"] == "token"
    path.write_text("{not json")
    with pytest.raises(ValueError, match="invalid JSON"):
        mode.MoDEConfig.from_json(path)


def test_derived_token_layout():
    assert tiny_config().n_tokens == 1 + 1 + 2 + 5
    assert tiny_config(noise_conditioning="film").n_tokens == 1 + 2 + 5
    assert tiny_config(noise_conditioning="attention").has_noise_token is False
    shared = tiny_config(shared_expert=True, n_experts=4, top_k=2)
    assert (shared.n_routed_experts, shared.routed_top_k) == (3, 1)


@pytest.mark.parametrize("arch, name", [("mode", "MoDEConfig"), ("dp-t", "DPTConfig"),
                                        ("dp-cnn", "DPCNNConfig")])
@pytest.mark.parametrize("overrides, field", [
    (dict(action_dim=0), "action_dim"),
    (dict(action_horizon=2.0), "action_horizon"),
    (dict(goal_dim=True), "goal_dim"),
    (dict(n_obs_tokens=-1), "n_obs_tokens"),
    (dict(sigma_data=0.0), "sigma_data"),
    (dict(sigma_data=float("inf")), "sigma_data"),
])
def test_every_denoiser_checks_the_token_layout_alike(arch, name, overrides, field):
    from mode.nn.registry import preset
    with pytest.raises(ValueError, match=rf"{name}\.{field}="):
        preset(arch, "small", **overrides)
    assert preset(arch, "small", sigma_data=1).sigma_data == 1.0      # stored as a float


@pytest.mark.parametrize("key, value, match", [
    ("steps", 0, r"PolicyConfig\.steps=0"),
    ("sigma_min", float("nan"), r"PolicyConfig\.sigma_min=nan"),
    ("sigma_max", 1e-4, "sigma_min <= sigma_max"),
    ("schedule", "cosine", "schedule='cosine'"),
    ("shift_pad", -1, r"PolicyConfig\.shift_pad=-1"),
    ("image_size", "128", r"PolicyConfig\.image_size='128'"),
])
def test_policy_config_refuses_a_bad_sampler_at_load_time(key, value, match):
    data = mode.PolicyConfig.create("small", state_dim=5, action_dim=3, chunk=4).to_dict()
    assert mode.PolicyConfig.from_dict(data).to_dict() == data
    data[key] = value
    with pytest.raises(ValueError, match=match):
        mode.PolicyConfig.from_dict(data)


def test_dp_t_config_refuses_a_non_number():
    from mode.nn.registry import preset
    with pytest.raises(ValueError, match=r"DPTConfig\.dropout='0.1'"):
        preset("dp-t", "small", dropout="0.1")
