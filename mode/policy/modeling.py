"""MoDEPolicy: observation encoders + normalisation + a denoiser + the DDIM sampler.

Observations use LeRobot's keys: "observation.state" [B, state_dim] float32,
"observation.images.<camera>" [B, 3, H, W] (uint8 or float in [0, 1]), and the goal as "task"
(a list of B instruction strings) or "observation.goal" [B, state_dim] (a goal state).
Actions leave the policy in the environment's units (un-normalised).

At inference (select_action, predict_action_chunk, the compiled policy) observations may also
come as a simulator gives them: numpy arrays or sequences instead of tensors, float64 states
and goals (cast to float32; a value beyond float32's range becomes inf and is refused), and one
unbatched observation ([state_dim], [3, H, W], a single instruction string), whose actions then
come back unbatched too ([action_dim] from select_action, [chunk, action_dim] from
predict_action_chunk). Training batches (forward) must be tensors as documented above.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch
from torch import Tensor, nn

from ..data.normalize import NormStats
from ..diffusion import EDM, Inpaint, make_inpaint, medoid, sample
from ..inference import ActionQueue
from ..nn.encoders import FiLMResNet, random_shift
from ..nn.registry import build_denoiser
from .checkpoint import check_weights, read_checkpoint, write_checkpoint
from .processor import lerobot_inputs
from .config import INFERENCE_SETTINGS, PolicyConfig
from .language import FrozenTextEncoder, TaskTable


class MoDEPolicy(ActionQueue, nn.Module):
    """reset / select_action (action queue) / predict_action_chunk / forward -> (loss, info)."""

    def __init__(self, config: PolicyConfig, stats: NormStats):
        super().__init__()
        if stats is None:
            raise ValueError("MoDEPolicy needs normalisation statistics (NormStats.compute)")
        self.config = config
        self.stats = stats
        self._check_stats(stats)
        self.model = build_denoiser(config.model)
        self.edm = EDM.for_model(self.model)
        self.image_encoders = nn.ModuleDict(
            {cam: FiLMResNet(config.resnet_depth, config.goal_dim) for cam in config.cameras})
        self.state_proj = (nn.Linear(config.state_dim, config.obs_dim)
                           if config.cameras and config.state_key else None)
        self.task_table = None
        self.text_encoder = None
        if config.goal == "task":
            if config.goal_encoder == "task-table":
                self.task_table = TaskTable(config.task_vocab, config.task_dim)
            else:
                # Frozen and not part of the state dict: it is rebuilt from its own package.
                object.__setattr__(self, "text_encoder", FrozenTextEncoder(config.goal_encoder))
        self.n_action_steps = config.n_action_steps
        self.replan_dims = tuple(config.replan_on_switch)
        self.switch_age = config.replan_switch_age
        self.reset()

    def _check_stats(self, stats: NormStats) -> None:
        cfg = self.config
        if stats.action_min.shape[-1] != cfg.action_dim:
            raise ValueError(f"normalisation statistics are for {tuple(stats.action_min.shape)} "
                             f"actions, the policy has action_dim={cfg.action_dim}")
        if cfg.state_key is not None:
            mean = stats.state_mean.get(cfg.state_key)
            if mean is None or mean.shape[-1] != cfg.state_dim:
                raise ValueError(f"normalisation statistics lack state {cfg.state_key!r} of size "
                                 f"{cfg.state_dim}")
            stats.state_affine(cfg.state_key, cfg.state_norm)   # min_max needs min / max

    # ---- observations -------------------------------------------------------------------
    def prepare_observation(self, obs: dict[str, Any]) -> tuple[dict[str, Any], bool]:
        """An inference observation as the policy reads it, and whether it was batched (see
        the module docstring for the conversion rule)."""
        cfg = self.config
        if not isinstance(obs, dict):
            raise ValueError(f"observation: expected a dict, got {type(obs).__name__}")
        obs = lerobot_inputs(obs, cfg)
        ranks = {f"observation.images.{c}": 3 for c in cfg.cameras}
        if cfg.state_key:
            ranks["observation.state"] = 1
        if cfg.goal == "state":
            ranks["observation.goal"] = 1
        out = dict(obs)
        batched = set()
        for key, rank in ranks.items():
            if key not in obs:
                continue
            v = obs[key]
            if not isinstance(v, Tensor):
                try:
                    v = torch.as_tensor(np.asarray(v))
                except (TypeError, ValueError) as err:
                    raise ValueError(f"{key}: expected a tensor or array, got "
                                     f"{type(obs[key]).__name__} ({err})") from None
            # float64 anywhere, and integer states / goals (not uint8), become float32; images
            # keep their dtype (uint8 or float in [0, 1]).
            image = key.startswith("observation.images.")
            integer = not v.is_floating_point() and v.dtype != torch.uint8
            if v.dtype == torch.float64 or (integer and not image):
                v = v.float()
            v = v.to(self.model_device)            # observations arrive on the CPU
            if v.dim() == rank:
                batched.add(False)
                v = v.unsqueeze(0)
            elif v.dim() == rank + 1:
                batched.add(True)
            out[key] = v
        if cfg.goal == "task" and isinstance(obs.get("task"), str):
            batched.add(False)
            out["task"] = [obs["task"]]
        elif cfg.goal == "task" and "task" in obs:
            batched.add(True)
        if len(batched) > 1:
            raise ValueError("observation: some inputs are batched and some are not; give all "
                             "with a leading batch dimension, or none")
        return out, batched != {False}

    def check_observation(self, obs: dict[str, Any]) -> int:
        """Raise ValueError naming the problem; returns the batch size."""
        cfg = self.config
        if not isinstance(obs, dict):
            raise ValueError(f"observation: expected a dict, got {type(obs).__name__}")
        need = ([("observation.state", (cfg.state_dim,))] if cfg.state_key else []) + \
            [(f"observation.images.{c}", (3, cfg.image_size, cfg.image_size)) for c in cfg.cameras]
        goal_key = "task" if cfg.goal == "task" else "observation.goal"
        missing = [k for k, _ in need if k not in obs] + ([goal_key] if goal_key not in obs else [])
        allowed = {k for k, _ in need} | {goal_key, "action", "action_mask", "dataset_id"}
        unknown = sorted(k for k in obs if k not in allowed and k.startswith(("observation", "task")))
        if missing or unknown:
            raise ValueError(f"observation: missing keys {missing}, unknown keys {unknown}")
        B = None
        for key, shape in need + ([("observation.goal", (cfg.state_dim,))] if cfg.goal == "state" else []):
            t = obs[key]
            if not isinstance(t, Tensor):
                raise ValueError(f"{key}: expected a torch.Tensor, got {type(t).__name__}")
            # A mixture member's smaller state is zero-padded to the common size in encode.
            short = self.stats.is_mixture and len(shape) == 1 and t.dim() == 2 and \
                0 < t.shape[1] <= shape[0]
            if not short and (t.dim() != len(shape) + 1 or tuple(t.shape[1:]) != shape):
                raise ValueError(f"{key}: expected shape [B, {', '.join(map(str, shape))}], got "
                                 f"{list(t.shape)}")
            if key.startswith("observation.images."):
                if t.dtype not in (torch.uint8, torch.float32):
                    raise ValueError(f"{key}: expected uint8 or float32 in [0, 1], got {t.dtype}")
            elif t.dtype != torch.float32:
                raise ValueError(f"{key}: expected float32, got {t.dtype}")
            if t.is_floating_point() and not torch.isfinite(t).all():
                raise ValueError(f"{key}: contains NaN or inf")
            if B is not None and t.shape[0] != B:
                raise ValueError(f"{key}: batch {t.shape[0]} differs from {B}")
            B = t.shape[0]
        if cfg.goal == "task":
            tasks = obs["task"]
            if not isinstance(tasks, (list, tuple)) or not all(isinstance(s, str) for s in tasks):
                raise ValueError("task: expected a list of instruction strings")
            if B is not None and len(tasks) != B:
                raise ValueError(f"task: {len(tasks)} instructions for a batch of {B}")
            B = len(tasks) if B is None else B
        if self.stats.is_mixture:
            if "dataset_id" not in obs:
                raise ValueError(f"dataset_id: this policy was trained on a mixture of "
                                 f"{self.stats.n_members} datasets; name the dataset of each "
                                 "sample (an int or [B] ints)")
            ids = torch.as_tensor(obs["dataset_id"])
            if ids.dim() > 1 or (ids.dim() == 1 and len(ids) != B) or ids.is_floating_point():
                raise ValueError(f"dataset_id: expected an int or [{B}] ints, got {obs['dataset_id']!r}")
            if ids.min() < 0 or ids.max() >= self.stats.n_members:
                raise ValueError(f"dataset_id {ids.tolist()}: outside the "
                                 f"{self.stats.n_members} datasets")
        return B

    def _member(self, obs: dict[str, Any]) -> Tensor | None:
        return torch.as_tensor(obs["dataset_id"]) if self.stats.is_mixture else None

    def switch_midpoint(self, obs: dict[str, Any]) -> Tensor:
        """The middle of each action dimension's range (ActionQueue's replan_on_switch)."""
        return self.stats.action_midpoint(self._member(obs))

    def _state(self, obs: dict[str, Any], key: str) -> Tensor:
        x = obs[key]
        if x.shape[-1] < self.config.state_dim:
            x = torch.nn.functional.pad(x, (0, self.config.state_dim - x.shape[-1]))
        return self.stats.normalize_state(self.config.state_key, x, self._member(obs),
                                          self.config.state_norm, self.config.state_min_scale)

    def goal_embedding(self, obs: dict[str, Any]) -> Tensor:
        cfg = self.config
        if cfg.goal == "state":
            return self._state(obs, "observation.goal")
        encoder = self.task_table if self.task_table is not None else self.text_encoder
        # The frozen text encoder is not a submodule (it stays on the CPU): move its output.
        return encoder(list(obs["task"])).float().to(self.model_device)

    @property
    def model_device(self) -> torch.device:
        return next(self.model.parameters()).device

    def encode(self, obs: dict[str, Any]) -> dict[str, Tensor]:
        """Observation dict -> the denoiser's conditioning {"goal", "obs"}."""
        cfg = self.config
        goal = self.goal_embedding(obs)
        tokens = []
        for cam, encoder in self.image_encoders.items():
            img = obs[f"observation.images.{cam}"]
            img = img.float() / 255.0 if img.dtype == torch.uint8 else img
            if self.training and cfg.shift_pad:
                img = random_shift(img, cfg.shift_pad)
            tokens.append(encoder(img, goal))
        if cfg.state_key:
            state = self._state(obs, "observation.state")
            tokens.append(state if self.state_proj is None else self.state_proj(state))
        return {"goal": goal, "obs": torch.stack(tokens, dim=1)}

    # ---- training and inference ----------------------------------------------------------
    def forward(self, batch: dict[str, Any], generator: Any = None,
                mask_total: Tensor | float | None = None) -> tuple[Tensor, dict[str, Tensor]]:
        """batch: observation keys + "action" [B, chunk, A] (+ "action_mask" [B, chunk]).

        `generator`: a torch.Generator or a mode.utils.draws.BatchDraws (a data-parallel shard);
        `mask_total`: real action steps over all shards (see EDM.loss). LeRobot's keys
        (action_is_pad, observation.image, task_index) are accepted (mode.policy.processor)."""
        if isinstance(batch, dict):
            batch = lerobot_inputs(batch, self.config)
        B = self.check_observation(batch)
        actions = batch.get("action")
        shape = (B, self.config.model.action_horizon, self.config.action_dim)
        if not isinstance(actions, Tensor) or tuple(actions.shape) != shape:
            raise ValueError(f"action: expected shape {list(shape)}, got "
                             f"{list(actions.shape) if isinstance(actions, Tensor) else actions}")
        if not torch.isfinite(actions).all():
            raise ValueError("action: contains NaN or inf")
        cond = self.encode(batch)
        member = self._member(batch)
        return self.edm.loss(self.model, self.stats.normalize_actions(actions, member), cond,
                             mask=batch.get("action_mask"), generator=generator,
                             mask_total=mask_total,
                             dim_mask=self.stats.action_dim_mask(member, B))

    def supports_rtc(self) -> bool:
        """Real-time chunking: predict_action_chunk takes LeRobot's inference_delay and
        prev_chunk_left_over (config.rtc_form: inpainting for any trained policy, or the
        trained form for a denoiser trained with prefixes; mode.diffusion.rtc)."""
        return True

    @torch.no_grad()
    def predict_action_chunk(self, obs: dict[str, Any], noise: Tensor | None = None,
                             inference_delay: int = 0,
                             prev_chunk_left_over: Tensor | None = None) -> Tensor:
        """[B, chunk, action_dim] actions in environment units; `noise` makes it deterministic.

        Real-time chunking: with prev_chunk_left_over ([B, T_prev, action_dim] or [T_prev,
        action_dim], environment units: the previous chunk's actions from this observation's step
        on, which the robot executes while this chunk is computed) and inference_delay d, the
        first d actions continue it (config.rtc_schedule: exactly, by default; config.rtc_form
        says whether by inpainting or the trained form)."""
        cfg = self.config
        return self.predict_with(obs, noise, lambda cond, n, inpaint=None: sample(
            self.model, cond, n, steps=cfg.steps, schedule=cfg.schedule,
            sigma_min=cfg.sigma_min, sigma_max=cfg.sigma_max, edm=self.edm, inpaint=inpaint),
            inference_delay=inference_delay, prev_chunk_left_over=prev_chunk_left_over)

    @torch.no_grad()
    def predict_with(self, obs: dict[str, Any], noise: Tensor | None,
                     sampler: Callable[..., Tensor], inference_delay: int = 0,
                     prev_chunk_left_over: Tensor | None = None) -> Tensor:
        """Encode (in eval mode), sample normalised actions with `sampler(cond, noise[,
        inpaint])`, un-normalise. Accepts the inference forms of the module docstring; unbatched
        in, unbatched out. A previous chunk to continue becomes an Inpaint (mode.diffusion.rtc)."""
        obs, batched = self.prepare_observation(obs)
        B = self.check_observation(obs)
        cfg = self.config
        N = cfg.n_samples                       # chunks per observation (their medoid returned)
        if noise is None:
            noise = torch.randn(B * N, cfg.model.action_horizon, cfg.action_dim,
                                device=self.model_device)
        elif N > 1 and (not isinstance(noise, Tensor) or noise.dim() != 3
                        or noise.shape[0] != B * N):
            raise ValueError(f"noise: n_samples={N} needs [{B} * {N}, chunk, action_dim] (the "
                             f"noises of observation b at rows b * {N} ...), got "
                             f"{tuple(getattr(noise, 'shape', ()))}")
        if N > 1 and (inference_delay or prev_chunk_left_over is not None):
            raise ValueError(f"n_samples={N} with real-time chunking (inference_delay, "
                             "prev_chunk_left_over): a consensus of chunks is not a "
                             "continuation of one; use n_samples=1")
        inpaint = self._inpaint(obs, noise, inference_delay, prev_chunk_left_over)
        was_training = self.training
        self.eval()
        try:
            cond = self.encode(obs)
            if N > 1:
                cond = {k: v.repeat_interleave(N, dim=0) for k, v in cond.items()}
            out = sampler(cond, noise) if inpaint is None else sampler(cond, noise, inpaint)
        finally:
            self.train(was_training)
        if N > 1:
            out = medoid(out.reshape(B, N, *out.shape[1:]))
        member = self._member(obs)
        actions = self.stats.snap_actions(self.stats.unnormalize_actions(out, member),
                                          cfg.binary_actions, member)
        if member is not None and bool((member == member.reshape(-1)[0]).all()):
            actions = actions[..., : int(self.stats.action_dims[member.reshape(-1)[0]])]
        return actions if batched else actions[0]

    def probe_observation(self, batch: int = 8, seed: int = 0) -> dict[str, Any]:
        """`batch` observations drawn from the policy's own statistics: states (and goal
        states) shift + scale * N(0, 1) per dimension, its tasks in turn, random camera images,
        the mixture's members in turn; the same for the same policy and seed."""
        cfg = self.config
        g = torch.Generator().manual_seed(seed)
        obs: dict[str, Any] = {}
        member = None
        if self.stats.is_mixture:
            member = torch.arange(batch) % self.stats.n_members
            obs["dataset_id"] = member

        def draw(key: str) -> Tensor:
            shift, scale = self.stats.state_affine(key, cfg.state_norm, cfg.state_min_scale)
            z = torch.randn(batch, cfg.state_dim, generator=g)
            rows = [t if t.dim() == 1 else t[member] for t in (shift, scale)]
            return (rows[0] + rows[1] * z[..., : rows[0].shape[-1]]).float()

        if cfg.state_key:
            obs["observation.state"] = draw(cfg.state_key)
        for cam in cfg.cameras:
            obs[f"observation.images.{cam}"] = torch.randint(
                0, 256, (batch, 3, cfg.image_size, cfg.image_size), generator=g, dtype=torch.uint8)
        if cfg.goal == "state":
            obs["observation.goal"] = draw(cfg.state_key)
        else:
            tasks = cfg.task_vocab or cfg.task_names or ["pick up the object"]
            obs["task"] = [tasks[i % len(tasks)] for i in range(batch)]
        return obs

    @torch.no_grad()
    def probe_conditioning(self, batch: int = 8, seed: int = 0) -> dict[str, Tensor]:
        """The denoiser conditioning of probe_observation(batch, seed): compile_cached's
        precision="auto" measures each precision on it."""
        obs = self.probe_observation(batch, seed)
        was_training = self.training
        self.eval()
        try:
            return self.encode(obs)
        finally:
            self.train(was_training)

    def _inpaint(self, obs: dict[str, Any], noise: Tensor, delay: int, prev: Any
                 ) -> Inpaint | None:
        """The previous chunk's remaining actions, normalised, as an Inpaint (None: no RTC)."""
        isint = isinstance(delay, int) and not isinstance(delay, bool)
        if not isint or delay < 0:
            raise ValueError(f"inference_delay={delay!r}: must be an int >= 0")
        if prev is None:
            if delay:
                raise ValueError(f"inference_delay={delay} needs prev_chunk_left_over (the "
                                 "previous chunk's actions not executed yet)")
            return None
        cfg = self.config
        prev = torch.as_tensor(prev, dtype=torch.float32, device=noise.device)
        if prev.dim() == 2:                            # one leftover for every sample
            prev = prev.unsqueeze(0).expand(noise.shape[0], *prev.shape)
        if prev.dim() != 3 or not 1 <= prev.shape[-1] <= cfg.action_dim:
            raise ValueError(f"prev_chunk_left_over: expected [B, T_prev, {cfg.action_dim}] or "
                             f"[T_prev, {cfg.action_dim}], got {tuple(prev.shape)}")
        if not torch.isfinite(prev).all():
            raise ValueError("prev_chunk_left_over: contains NaN or inf")
        if prev.shape[-1] < cfg.action_dim:            # a mixture member's smaller action size
            prev = torch.nn.functional.pad(prev, (0, cfg.action_dim - prev.shape[-1]))
        prev = self.stats.normalize_actions(prev, self._member(obs))
        return make_inpaint(prev, delay, cfg.model.action_horizon, noise, cfg.rtc_schedule,
                            cfg.rtc_horizon, trained_max=cfg.rtc_prefix_steps)

    # ---- persistence ---------------------------------------------------------------------
    def save_pretrained(self, directory: str | Path, state_dict: dict[str, Tensor] | None = None
                        ) -> None:
        """config.json + model.safetensors + normalization.safetensors (each written atomically).

        `state_dict` overrides the weights saved (e.g. the EMA weights)."""
        write_checkpoint(directory, self.config, self.stats, state_dict or self.state_dict())

    @classmethod
    def from_pretrained(cls, directory: str | Path, **settings: Any) -> "MoDEPolicy":
        """Load a saved policy. Never executes code from the directory (JSON + safetensors).
        `settings`: other values of the config's inference settings (INFERENCE_SETTINGS, e.g.
        n_action_steps=5, replan_on_switch=[6]), validated as the config is; the weights and
        statistics are the saved ones."""
        config, stats, weights = read_checkpoint(directory)
        unknown = sorted(set(settings) - set(INFERENCE_SETTINGS))
        if unknown:
            raise ValueError(f"from_pretrained: {unknown} are not inference settings; those "
                             f"are {list(INFERENCE_SETTINGS)}")
        if settings:
            config = dataclasses.replace(config, **settings)
        policy = cls(config, stats)
        check_weights(directory, policy.state_dict(), weights)
        policy.load_state_dict(weights)
        return policy.eval()
