"""MoDEPolicy: observation encoders + normalisation + the MoDE denoiser + the DDIM sampler.

Observations use LeRobot's keys: "observation.state" [B, state_dim] float32,
"observation.images.<camera>" [B, 3, H, W] (uint8 or float in [0, 1]), and the goal as "task"
(a list of B instruction strings) or "observation.goal" [B, state_dim] (a goal state).
Actions leave the policy in the environment's units (un-normalised).
"""

from __future__ import annotations

import json
from collections import deque
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable

import torch
from torch import Tensor, nn

from .atomic import atomic_write
from .config import DictConfig, check_finite_numbers, check_ints
from .data.normalize import NormStats
from .diffusion import EDM, get_sigmas, sample
from .language import FrozenTextEncoder, TaskTable
from .nn.denoisers import DenoiserConfig, architecture_of, build_denoiser, config_from_dict
from .nn.denoisers import preset as denoiser_preset
from .nn.encoders import FiLMResNet, random_shift

FORMAT_VERSION = 1
GOALS = ("task", "state")


class CheckpointError(ValueError):
    """A policy directory that is missing files, corrupt, or made for another architecture."""


@dataclass
class PolicyConfig(DictConfig):
    """What the policy observes and how it samples; `model` is the denoiser's config (MoDEConfig,
    or DPCNNConfig / DPTConfig for the paper's baselines).

    Built with PolicyConfig.create, which derives the denoiser's token layout (goal_dim, obs_dim,
    n_obs_tokens, action sizes) from the observation spec.
    """

    model: DenoiserConfig
    state_dim: int
    action_dim: int
    state_key: str | None = "state"
    """Dataset obs key of the low-dimensional state (None: images only)."""
    cameras: list[str] = field(default_factory=list)
    """Camera names; dataset key "<camera>_image" [T, H, W, 3] uint8."""
    image_size: int = 128
    resnet_depth: int = 18
    goal: str = "task"
    """"task": instructions through goal_encoder; "state": a goal state (normalised like the state)."""
    goal_encoder: str = "task-table"
    task_dim: int = 512
    task_vocab: list[str] = field(default_factory=list)
    steps: int = 10
    schedule: str = "exponential"
    sigma_min: float = 1e-3
    sigma_max: float = 80.0
    n_action_steps: int = 10
    """Actions executed from each predicted chunk before replanning (the paper: the whole chunk)."""
    shift_pad: int = 4
    """DrQ random-shift padding in training (0 disables)."""
    format_version: int = FORMAT_VERSION

    def __post_init__(self) -> None:
        if isinstance(self.model, dict):
            self.model = config_from_dict(self.model)

        def fail(name: str, why: str) -> None:
            raise ValueError(f"PolicyConfig.{name}={getattr(self, name)!r}: {why}")

        check_ints(self, ("action_dim", "image_size", "task_dim", "steps", "n_action_steps",
                          "format_version"))
        check_ints(self, ("state_dim", "shift_pad"), minimum=0)
        check_finite_numbers(self, ("sigma_min", "sigma_max"))
        try:                  # the sampler's own checks, at load time rather than first use
            get_sigmas(self.schedule, self.steps, self.sigma_min, self.sigma_max)
        except ValueError as e:
            raise ValueError(f"PolicyConfig: {e}") from None
        if self.goal not in GOALS:
            fail("goal", f"must be one of {GOALS}")
        if self.state_key is None and not self.cameras:
            fail("cameras", "a policy needs a state or at least one camera")
        if self.resnet_depth not in (18, 50):
            fail("resnet_depth", "must be 18 or 50")
        if self.goal == "state" and self.state_key is None:
            fail("goal", "goal='state' needs a state_key")
        if not 1 <= self.n_action_steps <= self.model.action_horizon:
            fail("n_action_steps", f"must be in [1, action_horizon={self.model.action_horizon}]")
        m = self.model
        expected = dict(action_dim=self.action_dim, goal_dim=self.goal_dim,
                        obs_dim=self.obs_dim, n_obs_tokens=self.n_obs_tokens)
        for key, value in expected.items():
            if getattr(m, key) != value:
                raise ValueError(f"PolicyConfig.model.{key}={getattr(m, key)} does not match the "
                                 f"observation spec ({value}); build it with PolicyConfig.create")
        if self.format_version != FORMAT_VERSION:
            fail("format_version", f"this mode reads version {FORMAT_VERSION}")

    @property
    def architecture(self) -> str:
        return architecture_of(self.model)

    @property
    def image_feature_dim(self) -> int:
        return 512 if self.resnet_depth == 18 else 2048

    @property
    def obs_dim(self) -> int:
        return self.image_feature_dim if self.cameras else self.state_dim

    @property
    def n_obs_tokens(self) -> int:
        return len(self.cameras) + int(self.state_key is not None)

    @property
    def goal_dim(self) -> int:
        if self.goal == "state":
            return self.state_dim
        if self.goal_encoder == "task-table":
            return self.task_dim
        if self.goal_encoder == "minilm":
            return 384
        return FrozenTextEncoder(self.goal_encoder).dim        # a local CLIP: read its config

    @classmethod
    def create(cls, preset: str = "small", *, state_dim: int, action_dim: int,
               chunk: int = 10, model_overrides: dict[str, Any] | None = None,
               architecture: str = "mode", **fields_: Any) -> "PolicyConfig":
        """A policy config whose denoiser comes from a preset ("small", "paper") of
        `architecture` ("mode", "dp-cnn", "dp-t") plus overrides."""
        probe = cls.__new__(cls)                  # derive sizes before validation
        probe.__dict__.update(state_dim=state_dim, action_dim=action_dim,
                              **{f: fields_.get(f, d) for f, d in (
                                  ("state_key", "state"), ("cameras", []), ("resnet_depth", 18),
                                  ("goal", "task"), ("goal_encoder", "task-table"),
                                  ("task_dim", 512))})
        model = denoiser_preset(architecture, preset, action_dim=action_dim, action_horizon=chunk,
                                goal_dim=probe.goal_dim, obs_dim=probe.obs_dim,
                                n_obs_tokens=probe.n_obs_tokens, **(model_overrides or {}))
        fields_.setdefault("n_action_steps", chunk)
        return cls(model=model, state_dim=state_dim, action_dim=action_dim, **fields_)

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["model"] = self.model.to_dict()
        return d


class ActionQueue:
    """select_action over predicted chunks: executes n_action_steps actions, then replans."""

    n_action_steps: int

    def reset(self) -> None:
        self._queue: deque[Tensor] = deque()

    @torch.no_grad()
    def select_action(self, obs: dict[str, Any]) -> Tensor:
        """[B, action_dim]: the next action of the current chunk; replans when the queue empties."""
        if not self._queue:
            chunk = self.predict_action_chunk(obs)
            self._queue.extend(chunk[:, : self.n_action_steps].unbind(dim=1))
        return self._queue.popleft()

    def predict_action_chunk(self, obs: dict[str, Any], noise: Tensor | None = None) -> Tensor:
        raise NotImplementedError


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

    # ---- observations -------------------------------------------------------------------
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

    def _state(self, obs: dict[str, Any], key: str) -> Tensor:
        x = obs[key]
        if x.shape[-1] < self.config.state_dim:
            x = torch.nn.functional.pad(x, (0, self.config.state_dim - x.shape[-1]))
        return self.stats.normalize_state(self.config.state_key, x, self._member(obs))

    def goal_embedding(self, obs: dict[str, Any]) -> Tensor:
        cfg = self.config
        if cfg.goal == "state":
            return self._state(obs, "observation.goal")
        encoder = self.task_table if self.task_table is not None else self.text_encoder
        return encoder(list(obs["task"])).float()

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

        `generator`: a torch.Generator or a mode.draws.BatchDraws (a data-parallel shard);
        `mask_total`: real action steps over all shards (see EDM.loss)."""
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

    @torch.no_grad()
    def predict_action_chunk(self, obs: dict[str, Any], noise: Tensor | None = None) -> Tensor:
        """[B, chunk, action_dim] actions in environment units; `noise` makes it deterministic."""
        cfg = self.config
        return self.predict_with(obs, noise, lambda cond, n: sample(
            self.model, cond, n, steps=cfg.steps, schedule=cfg.schedule,
            sigma_min=cfg.sigma_min, sigma_max=cfg.sigma_max, edm=self.edm))

    @torch.no_grad()
    def predict_with(self, obs: dict[str, Any], noise: Tensor | None,
                     sampler: Callable[[dict[str, Tensor], Tensor], Tensor]) -> Tensor:
        """Encode (in eval mode), sample normalised actions with `sampler`, un-normalise."""
        B = self.check_observation(obs)
        cfg = self.config
        if noise is None:
            noise = torch.randn(B, cfg.model.action_horizon, cfg.action_dim,
                                device=next(self.model.parameters()).device)
        was_training = self.training
        self.eval()
        try:
            out = sampler(self.encode(obs), noise)
        finally:
            self.train(was_training)
        member = self._member(obs)
        actions = self.stats.unnormalize_actions(out, member)
        if member is not None and bool((member == member.reshape(-1)[0]).all()):
            actions = actions[..., : int(self.stats.action_dims[member.reshape(-1)[0]])]
        return actions

    # ---- persistence ---------------------------------------------------------------------
    def save_pretrained(self, directory: str | Path, state_dict: dict[str, Tensor] | None = None
                        ) -> None:
        """config.json + model.safetensors + normalization.safetensors (each written atomically).

        `state_dict` overrides the weights saved (e.g. the EMA weights)."""
        from safetensors.torch import save_file
        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        weights = {k: v.detach().contiguous() for k, v in (state_dict or self.state_dict()).items()}
        atomic_write(directory / "model.safetensors",
                      lambda p: save_file(weights, str(p), metadata={"format": "pt"}))
        atomic_write(directory / "normalization.safetensors",
                      lambda p: save_file(self.stats.to_tensors(), str(p)))
        atomic_write(directory / "config.json",
                      lambda p: p.write_text(json.dumps(self.config.to_dict(), indent=2) + "\n"))

    @classmethod
    def from_pretrained(cls, directory: str | Path) -> "MoDEPolicy":
        """Load a saved policy. Never executes code from the directory (JSON + safetensors)."""
        from safetensors import SafetensorError
        from safetensors.torch import load_file
        directory = Path(directory)
        for name in ("config.json", "model.safetensors", "normalization.safetensors"):
            if not (directory / name).is_file():
                raise CheckpointError(f"{directory}: missing {name}")
        try:
            raw = json.loads((directory / "config.json").read_text())
        except json.JSONDecodeError as err:
            raise CheckpointError(f"{directory}/config.json: invalid JSON ({err})") from None
        if raw.get("format_version") != FORMAT_VERSION:
            raise CheckpointError(f"{directory}: format_version {raw.get('format_version')!r}, "
                                  f"this mode reads {FORMAT_VERSION}")
        try:
            config = PolicyConfig.from_dict(raw)
            stats = NormStats.from_tensors(load_file(str(directory / "normalization.safetensors")))
            weights = load_file(str(directory / "model.safetensors"))
        except (SafetensorError, OSError) as err:
            raise CheckpointError(f"{directory}: corrupt or truncated file ({err})") from None
        except ValueError as err:
            raise CheckpointError(f"{directory}: {err}") from None
        policy = cls(config, stats)
        expected = policy.state_dict()
        missing = sorted(set(expected) - set(weights))
        unexpected = sorted(set(weights) - set(expected))
        wrong = sorted(k for k in set(expected) & set(weights)
                       if expected[k].shape != weights[k].shape)
        if missing or unexpected or wrong:
            raise CheckpointError(f"{directory}: weights do not match the config (missing "
                                  f"{missing[:5]}, unexpected {unexpected[:5]}, wrong shape "
                                  f"{wrong[:5]})")
        policy.load_state_dict(weights)
        return policy.eval()


class CachedPolicy(ActionQueue):
    """compile_cached(policy): the policy's encoders with the cached denoiser; the schedule
    defaults to the policy's own sampling settings."""

    def __init__(self, policy: MoDEPolicy, **kwargs: Any):
        from .cache import CachedMoDE
        cfg = policy.config
        kwargs = {"steps": cfg.steps, "schedule": cfg.schedule, "sigma_min": cfg.sigma_min,
                  "sigma_max": cfg.sigma_max, **{k: v for k, v in kwargs.items() if v is not None}}
        self.policy = policy
        self.fast = CachedMoDE(policy.model, **kwargs)
        self.n_action_steps = cfg.n_action_steps
        self.reset()

    def predict_action_chunk(self, obs: dict[str, Any], noise: Tensor | None = None) -> Tensor:
        return self.policy.predict_with(obs, noise, self.fast.sample)


def collate(items: list[dict[str, Any]], config: PolicyConfig) -> dict[str, Any]:
    """DemoDataset items -> a policy batch with LeRobot keys."""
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
