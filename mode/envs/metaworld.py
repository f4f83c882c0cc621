"""Meta-World tasks (v3, goal observable) with fresh seeded layouts, cameras and instructions.

`MetaWorldTask(name, cameras)` wraps one environment: `reset(seed)` draws the layout from `seed`
(the same seed gives the same layout, so a recorded episode replays exactly), observations are
{"state": [39] float32, "<camera>_image": [H, W, 3] uint8} as the HDF5 layout stores them, and
`step` reports success. `ScriptedExpert` drives Meta-World's hand-written expert policies through
the same `reset` / `select_action` interface as a learned policy.

Rendering uses mujoco.Renderer offscreen (set MUJOCO_GL=egl before mujoco is first imported; this
module sets it when unset) with the fast settings measured in DESIGN.md section 7 (no
multisampling, shadows or reflections: ~10 ms instead of ~100 ms per 128^2 frame). Meta-World's
corner cameras are mounted upside down (their up axis points at the floor); frames from a camera
whose up axis points down are rotated by 180 degrees so every image is right side up.
"""

from __future__ import annotations

import os
import warnings
from typing import Any

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")

MAX_STEPS = 500
STATE_DIM = 39
ACTION_DIM = 4
CAMERAS = ("corner", "corner2", "corner3", "corner4", "topview", "behindGripper", "gripperPOV")

MT10 = ("reach-v3", "push-v3", "pick-place-v3", "door-open-v3", "drawer-open-v3",
        "drawer-close-v3", "button-press-topdown-v3", "peg-insert-side-v3", "window-open-v3",
        "window-close-v3")

# One short instruction per task (Meta-World ships none), in Meta-World's task order.
INSTRUCTIONS = {
    "assembly-v3": "pick up the nut and put it on the peg",
    "basketball-v3": "dunk the basketball into the hoop",
    "bin-picking-v3": "move the puck from one bin to the other",
    "box-close-v3": "put the lid on the box",
    "button-press-topdown-v3": "press the button from the top",
    "button-press-topdown-wall-v3": "press the button behind the wall from the top",
    "button-press-v3": "press the button",
    "button-press-wall-v3": "press the button behind the wall",
    "coffee-button-v3": "push the button on the coffee machine",
    "coffee-pull-v3": "pull the mug away from the coffee machine",
    "coffee-push-v3": "push the mug under the coffee machine",
    "dial-turn-v3": "turn the dial",
    "disassemble-v3": "pick the nut off the peg",
    "door-close-v3": "close the door",
    "door-lock-v3": "lock the door by turning the lock",
    "door-open-v3": "open the door",
    "door-unlock-v3": "unlock the door by turning the lock",
    "hand-insert-v3": "insert the hand into the hole",
    "drawer-close-v3": "close the drawer",
    "drawer-open-v3": "open the drawer",
    "faucet-open-v3": "turn the faucet on",
    "faucet-close-v3": "turn the faucet off",
    "hammer-v3": "hammer the nail into the wall",
    "handle-press-side-v3": "press the handle down from the side",
    "handle-press-v3": "press the handle down",
    "handle-pull-side-v3": "pull the handle up from the side",
    "handle-pull-v3": "pull the handle up",
    "lever-pull-v3": "pull the lever up",
    "pick-place-wall-v3": "pick up the puck and place it behind the wall",
    "pick-out-of-hole-v3": "pick the puck out of the hole",
    "pick-place-v3": "pick up the puck and place it at the goal",
    "plate-slide-v3": "slide the plate into the cabinet",
    "plate-slide-side-v3": "slide the plate into the cabinet from the side",
    "plate-slide-back-v3": "slide the plate out of the cabinet",
    "plate-slide-back-side-v3": "slide the plate out of the cabinet to the side",
    "peg-insert-side-v3": "insert the peg into the hole from the side",
    "peg-unplug-side-v3": "unplug the peg from the side",
    "soccer-v3": "kick the ball into the goal",
    "stick-push-v3": "grab the stick and push the box with it",
    "stick-pull-v3": "grab the stick and pull the box with it",
    "push-v3": "push the puck to the goal",
    "push-wall-v3": "push the puck around the wall to the goal",
    "push-back-v3": "push the puck back to the goal",
    "reach-v3": "reach the goal position",
    "reach-wall-v3": "reach the goal position behind the wall",
    "shelf-place-v3": "pick up the puck and place it on the shelf",
    "sweep-into-v3": "sweep the puck into the hole",
    "sweep-v3": "sweep the puck off the table",
    "window-open-v3": "slide the window open",
    "window-close-v3": "slide the window closed",
}
MT50 = tuple(INSTRUCTIONS)


def resolve_tasks(spec: str | list[str]) -> list[str]:
    """"mt10" | "mt50" | comma-separated task names (with or without the "-v3" suffix)."""
    if isinstance(spec, str):
        key = spec.lower().removeprefix("metaworld-")
        if key == "mt10":
            return list(MT10)
        if key == "mt50":
            return list(MT50)
        spec = [s for s in spec.split(",") if s.strip()]
    tasks = [s.strip() if s.strip().endswith("-v3") else f"{s.strip()}-v3" for s in spec]
    unknown = [t for t in tasks if t not in INSTRUCTIONS]
    if unknown or not tasks:
        raise ValueError(f"unknown Meta-World task(s) {unknown or spec!r}; use mt10, mt50 or "
                         f"names such as {', '.join(MT10[:3])}")
    return tasks


def fast_render_settings(model: Any) -> None:
    model.vis.quality.offsamples = 0
    model.light_castshadow[:] = 0
    model.mat_reflectance[:] = 0


def check_gl() -> None:
    """mujoco picks its OpenGL backend once, at import: fail clearly if that was a windowed one
    on a machine without a display."""
    import mujoco
    backend = getattr(getattr(mujoco, "gl_context", None), "GLContext", None)
    name = getattr(backend, "__module__", "")
    if name.endswith("glfw") and not os.environ.get("DISPLAY"):
        raise RuntimeError("mujoco was imported with the GLFW (windowed) backend and there is no "
                           "display: set MUJOCO_GL=egl (or osmesa) before mujoco is imported")


class MetaWorldTask:
    """One goal-observable Meta-World task; every reset(seed) draws a fresh layout from `seed`."""

    def __init__(self, name: str, cameras: tuple[str, ...] | list[str] = (), size: int = 128,
                 state: bool = True):
        """`state`: whether policy_obs includes the 39-d state (an image-only policy has no
        state input and refuses an observation that carries one)."""
        from metaworld.env_dict import ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE

        (self.name,) = resolve_tasks([name])
        bad = [c for c in cameras if c not in CAMERAS]
        if bad:
            raise ValueError(f"unknown camera(s) {bad}; Meta-World has {list(CAMERAS)}")
        if size < 16:
            raise ValueError(f"image size {size}: must be >= 16")
        self.instruction = INSTRUCTIONS[self.name]
        self.cameras, self.size, self.state = tuple(cameras), size, state
        self.env = ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE[f"{self.name}-goal-observable"]()
        self.env._freeze_rand_vec = False          # a new layout per reset ...
        self.env.seeded_rand_vec = True            # ... drawn from the env's seeded generator
        self.max_steps = MAX_STEPS
        self._renderer = None
        self._seg_renderer = None
        self.t = 0

    # ---- episodes ----------------------------------------------------------------------
    def reset(self, seed: int) -> dict[str, np.ndarray]:
        self.env.seed(int(seed))
        state, _ = self.env.reset()
        self.t, self.reward = 0, 0.0
        return self.observe(state)

    def step(self, action: np.ndarray) -> tuple[dict[str, np.ndarray], bool, bool]:
        """-> (observation, success, done); done at success or after MAX_STEPS steps."""
        action = np.asarray(action, dtype=np.float64).reshape(-1)
        if action.shape != (ACTION_DIM,) or not np.isfinite(action).all():
            raise ValueError(f"{self.name}: action must be {ACTION_DIM} finite numbers, got "
                             f"{action!r}")
        state, reward, _, truncated, info = self.env.step(np.clip(action, -1.0, 1.0))
        self.t += 1
        self.reward = float(reward)                # the last step's (lerobot-eval's metrics)
        success = bool(info["success"])
        return self.observe(state), success, success or truncated or self.t >= self.max_steps

    def policy_obs(self, obs: dict[str, np.ndarray]) -> dict[str, Any]:
        return policy_obs(obs, self.instruction, self.state)

    def observe(self, state: np.ndarray) -> dict[str, np.ndarray]:
        obs = {"state": np.asarray(state, dtype=np.float32)}
        for cam in self.cameras:
            obs[f"{cam}_image"] = self.render(cam)
        return obs

    # ---- cameras -----------------------------------------------------------------------
    def _flipped(self, camera: str) -> bool:
        import mujoco
        cam = mujoco.mj_name2id(self.env.model, mujoco.mjtObj.mjOBJ_CAMERA, camera)
        up = self.env.data.cam_xmat[cam].reshape(3, 3)[:, 1]    # the camera's image-up axis
        return bool(up[2] < 0)

    def _orient(self, image: np.ndarray, camera: str) -> np.ndarray:
        return np.ascontiguousarray(image[::-1, ::-1]) if self._flipped(camera) else image

    def render(self, camera: str, size: int | None = None) -> np.ndarray:
        """[H, W, 3] uint8, right side up."""
        import mujoco
        size = size or self.size
        if self._renderer is None or self._renderer.height != size:
            check_gl()
            fast_render_settings(self.env.model)
            self._renderer = mujoco.Renderer(self.env.model, size, size)
        self._renderer.update_scene(self.env.data, camera=camera)
        return self._orient(self._renderer.render(), camera)

    def render_segmentation(self, camera: str) -> np.ndarray:
        """[H, W] geom id per pixel (-1 for none), oriented like render(); for tests."""
        import mujoco
        if self._seg_renderer is None:
            check_gl()
            self._seg_renderer = mujoco.Renderer(self.env.model, self.size, self.size)
            self._seg_renderer.enable_segmentation_rendering()
        self._seg_renderer.update_scene(self.env.data, camera=camera)
        seg = self._seg_renderer.render()
        ids = np.where(seg[..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM), seg[..., 0], -1)
        return self._orient(ids, camera)

    def close(self) -> None:
        for r in (self._renderer, self._seg_renderer):
            if r is not None:
                r.close()
        self._renderer = self._seg_renderer = None
        self.env.close()


def policy_obs(obs: dict[str, np.ndarray], instruction: str, state: bool = True
               ) -> dict[str, Any]:
    """An environment observation -> a batch-1 policy observation with LeRobot keys
    (without "observation.state" when `state` is False)."""
    import torch
    out: dict[str, Any] = {"task": [instruction]}
    if state:
        out["observation.state"] = torch.from_numpy(obs["state"])[None]
    for key, value in obs.items():
        if key.endswith("_image"):
            out[f"observation.images.{key[:-len('_image')]}"] = \
                torch.from_numpy(value).permute(2, 0, 1)[None]
    return out


class ScriptedExpert:
    """Meta-World's scripted expert for one task, behind the policy interface (reset,
    select_action on LeRobot-keyed observations with batch size 1)."""

    def __init__(self, task: str):
        from metaworld.policies import ENV_POLICY_MAP

        (self.task,) = resolve_tasks([task])
        self._policy = ENV_POLICY_MAP[self.task]()

    def reset(self) -> None:
        pass

    def select_action(self, obs: dict[str, Any]) -> np.ndarray:
        state = np.asarray(obs["observation.state"], dtype=np.float64).reshape(-1)
        with warnings.catch_warnings():            # "Constant(s) may be too high": we clip
            warnings.simplefilter("ignore", UserWarning)
            action = self._policy.get_action(state)
        return np.clip(action, -1.0, 1.0)[None].astype(np.float32)
