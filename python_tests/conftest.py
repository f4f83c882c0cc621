"""Shared fixtures. The tests run against the installed package, never the source folder."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

import mode

SOURCE_PACKAGE = Path(__file__).resolve().parent.parent / "mode"
# An editable install (pip install -e, scikit-build-core) imports the sources with the extension
# from its build folder; a plain source folder has no extension, or a stale one built in place.
if Path(mode.__file__).resolve().parent == SOURCE_PACKAGE and \
        Path(mode._C.__file__).resolve().parent == SOURCE_PACKAGE:
    raise RuntimeError(
        f"python_tests imported mode from the source folder {SOURCE_PACKAGE}; install it with "
        "`pip install .` and run `pytest python_tests` (not `python -m pytest`) from the repo root")


def tiny_config(**overrides) -> mode.MoDEConfig:
    """A few-thousand-parameter MoDE with the paper's token layout shape (goal + 2 obs tokens)."""
    base = dict(embed_dim=32, n_layers=2, n_heads=4, n_experts=4, top_k=2, action_dim=3,
                action_horizon=5, goal_dim=6, obs_dim=7, n_obs_tokens=2)
    base.update(overrides)
    return mode.MoDEConfig(**base)


def random_cond(cfg: mode.MoDEConfig, batch: int, generator: torch.Generator | None = None):
    cond = {"goal": torch.randn(batch, cfg.goal_dim, generator=generator)}
    if cfg.n_obs_tokens:
        cond["obs"] = torch.randn(batch, cfg.n_obs_tokens, cfg.obs_dim, generator=generator)
    return cond


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)
