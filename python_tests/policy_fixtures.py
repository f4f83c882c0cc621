"""Small synthetic multitask demonstrations written in the robomimic/LIBERO HDF5 layout."""

from __future__ import annotations

import numpy as np
import torch

import mode

TASKS = ["push the red block", "open the drawer", "turn the faucet"]


def synthetic_episodes(n_per_task: int = 6, length=(25, 40), state_dim: int = 6,
                       action_dim: int = 3, seed: int = 0, image_size: int | None = None):
    """Each task acts with its own linear-tanh law of the state; states follow the actions."""
    rng = np.random.default_rng(seed)
    laws = [rng.normal(size=(action_dim, state_dim)) for _ in TASKS]
    mix = rng.normal(size=(state_dim, action_dim)) * 0.3
    episodes = []
    for t_id, task in enumerate(TASKS):
        for _ in range(n_per_task):
            T = int(rng.integers(*length))
            s = rng.normal(size=state_dim)
            states, actions = [], []
            for _ in range(T):
                a = np.tanh(laws[t_id] @ s)
                states.append(s.copy())
                actions.append(a)
                s = 0.9 * s + mix @ a + 0.05 * rng.normal(size=state_dim)
            obs = {"state": np.array(states, np.float32)}
            if image_size:
                obs["corner_image"] = rng.integers(0, 255, size=(T, image_size, image_size, 3),
                                                   dtype=np.uint8)
            episodes.append({"actions": np.array(actions, np.float32), "obs": obs,
                             "instruction": task})
    return episodes


def make_file(path, **kwargs) -> str:
    mode.write_demos(path, synthetic_episodes(**kwargs), attrs={"env": "synthetic"})
    return str(path)


def tiny_policy(dataset, **fields):
    stats = mode.NormStats.compute(dataset, ["state"])
    overrides = dict(embed_dim=64, n_layers=2, n_heads=4, attn_dropout=0.0, resid_dropout=0.0,
                     mlp_dropout=0.0)
    if fields.pop("replace_model_overrides", False):      # another architecture's fields
        overrides = {}
    overrides.update(fields.pop("model_overrides", {}))
    cfg = mode.PolicyConfig.create("small", state_dim=6, action_dim=3, chunk=5,
                                   task_vocab=sorted(set(dataset.instructions.values())),
                                   task_dim=32, steps=fields.pop("steps", 10),
                                   model_overrides=overrides, **fields)
    return mode.MoDEPolicy(cfg, stats)


def obs_batch(dataset, idx):
    """Observations (no actions) of dataset windows, with the state + task layout of
    tiny_policy."""
    from mode.data import collate
    config = mode.PolicyConfig.create("small", state_dim=6, action_dim=3, chunk=5)
    batch = collate([dataset[i] for i in idx], config)
    return {k: v for k, v in batch.items() if not k.startswith("action")}


def spread(policy, seed=0):
    """Spread the weights (routes that differ between steps, actions that depend on the input)."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in policy.model.parameters():
            p.add_(0.05 * torch.randn(p.shape, generator=g))
        for block in policy.model.blocks:
            if block.moe.router is not None:
                block.moe.router.net[-1].weight.mul_(40)
    return policy.eval()
