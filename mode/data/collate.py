"""collate: dataset items -> a policy batch with LeRobot's keys."""

from __future__ import annotations

from typing import Any

import torch


def collate(items: list[dict[str, Any]], config: Any) -> dict[str, Any]:
    """DemoDataset items -> a policy batch with LeRobot keys. `config` (a PolicyConfig) gives
    state_key, cameras and goal ("task" or "state")."""
    batch: dict[str, Any] = {"action": torch.stack([it["actions"] for it in items]),
                             "action_mask": torch.stack([it["action_mask"] for it in items])}
    if config.state_key:
        batch["observation.state"] = torch.stack(
            [it["obs"][config.state_key].float() for it in items])
    for cam in config.cameras:
        batch[f"observation.images.{cam}"] = torch.stack(
            [it["obs"][f"{cam}_image"].permute(2, 0, 1) for it in items])
    if "dataset_id" in items[0]:
        batch["dataset_id"] = torch.tensor([it["dataset_id"] for it in items])
    if config.goal == "task":
        batch["task"] = [it["instruction"] for it in items]
    else:
        batch["observation.goal"] = torch.stack([it["goal_state"] for it in items])
    return batch
