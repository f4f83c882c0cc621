"""LeRobot's batch keys and image sizes onto the ones the policy reads (its input processor).

A LeRobot batch differs from mode's in four ways, each mapped here by one rule:
- "action_is_pad" [B, chunk] (True = padding) is the complement of mode's "action_mask"
  (1 = real). Both given must agree.
- "observation.image" (LeRobot's single camera) is "observation.images.<camera>" of a policy
  with exactly one camera.
- "task_index" [B] names the goal through the policy's task_names (the tasks of the v3
  dataset it was trained on, by index) when no "task" strings come with it; a goal-state policy
  ignores it (it is the dataset's bookkeeping, like "episode_index").
- A camera image of another size is centre-cropped to a square (the shorter side's length) and
  resized to image_size, bilinear with antialiasing; a uint8 image stays uint8 (rounded).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor


def fit_image(img: Tensor, size: int) -> Tensor:
    """[..., 3, H, W] -> [..., 3, size, size] by the rule of the module docstring."""
    H, W = img.shape[-2:]
    if H == W == size:
        return img
    side = min(H, W)
    top, left = (H - side) // 2, (W - side) // 2
    crop = img[..., top:top + side, left:left + side]
    lead = crop.shape[:-3]
    x = crop.reshape(-1, *crop.shape[-3:]).float()
    if side != size:
        x = F.interpolate(x, size=(size, size), mode="bilinear", align_corners=False,
                          antialias=True)
    if img.dtype == torch.uint8:
        x = x.round().clamp(0, 255).to(torch.uint8)
    return x.reshape(*lead, *x.shape[-3:])


def tensor(x: Any) -> Tensor:
    return x if isinstance(x, Tensor) else torch.as_tensor(np.asarray(x))


def lerobot_inputs(batch: dict[str, Any], config: Any) -> dict[str, Any]:
    """`batch` (a training batch or an observation) with LeRobot's keys renamed to mode's and
    images fitted to config.image_size; a batch without them comes back unchanged."""
    keys = ("action_is_pad", "observation.image", "task_index")
    if not any(k in batch for k in keys) and not config.cameras:
        return batch
    out = dict(batch)
    if "action_is_pad" in out:
        pad = tensor(out.pop("action_is_pad"))
        if pad.dtype != torch.bool:
            raise ValueError(f"action_is_pad: expected booleans (True = padding), got {pad.dtype}")
        mask = (~pad).float()
        if "action_mask" in out:
            given = tensor(out["action_mask"]).float()
            if not torch.equal(given, mask.to(given.device)):
                raise ValueError("action_is_pad and action_mask disagree (action_mask = not "
                                 "action_is_pad); give one of them")
        out["action_mask"] = mask
    if "observation.image" in out:
        if len(config.cameras) != 1:
            raise ValueError(f"observation.image (LeRobot's single camera): this policy has "
                             f"cameras {config.cameras}; give observation.images.<camera>")
        key = f"observation.images.{config.cameras[0]}"
        if key in out:
            raise ValueError(f"both observation.image and {key}: give one")
        out[key] = out.pop("observation.image")
    if "task_index" in out:
        index = out.pop("task_index")
        if config.goal == "task" and "task" not in out:
            out["task"] = tasks_of(index, config.task_names)
    for cam in config.cameras:
        key = f"observation.images.{cam}"
        if key in out:
            img = tensor(out[key])
            if img.dim() >= 3 and img.shape[-3] == 3:
                out[key] = fit_image(img, config.image_size)
    return out


def tasks_of(index: Any, names: list[str]) -> "str | list[str]":
    """Task strings of task_index values (an int gives one string, [B] a list)."""
    if not names:
        raise ValueError("task_index: this policy has no task_names (it was not trained on a "
                         "LeRobot dataset); give the instructions as 'task' strings")
    ids = tensor(index)
    if ids.is_floating_point() or ids.dim() > 1:
        raise ValueError(f"task_index: expected an int or [B] ints, got {index!r}")
    flat = ids.reshape(-1).tolist()
    bad = [i for i in flat if not 0 <= i < len(names)]
    if bad:
        raise ValueError(f"task_index {bad}: outside the policy's {len(names)} tasks")
    texts = [names[i] for i in flat]
    return texts[0] if ids.dim() == 0 else texts
