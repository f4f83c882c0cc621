"""PolicyConfig: what a policy observes, its denoiser and how it samples (validated, JSON)."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any

from ..diffusion import RTC_SCHEDULES, get_sigmas
from ..nn.registry import DenoiserConfig, architecture_of, config_from_dict
from ..nn.registry import preset as denoiser_preset
from ..utils.validation import DictConfig, check_finite_numbers, check_ints
from .language import FrozenTextEncoder

FORMAT_VERSION = 1
# Fields that change how a trained policy acts and not what it learned: a saved policy can be
# loaded with other values (MoDEPolicy.from_pretrained(path, **settings), mode eval --setting).
INFERENCE_SETTINGS = ("steps", "schedule", "sigma_min", "sigma_max", "n_action_steps",
                      "binary_actions", "replan_on_switch", "replan_switch_age", "rtc",
                      "rtc_schedule", "rtc_horizon", "n_samples")
GOALS = ("task", "state")
RTC_FORMS = ("auto", "inpaint", "trained")
STATE_NORMS = ("mean_std", "min_max")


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
    """Side of the square images the encoders see; others are centre-cropped to a square and
    resized (mode.policy.processor.fit_image)."""
    resnet_depth: int = 18
    goal: str = "task"
    """"task": instructions through goal_encoder; "state": a goal state (normalised like the state)."""
    goal_encoder: str = "task-table"
    task_dim: int = 512
    task_vocab: list[str] = field(default_factory=list)
    task_names: list[str] = field(default_factory=list)
    """The training dataset's tasks by LeRobot task_index (v3 datasets), so that a batch may
    name its goal by "task_index"; empty for HDF5 data."""
    steps: int = 10
    schedule: str = "exponential"
    sigma_min: float = 1e-3
    sigma_max: float = 80.0
    n_action_steps: int = 10
    """Actions executed from each predicted chunk before replanning (the paper: the whole chunk)."""
    binary_actions: list[int] = field(default_factory=list)
    """Action dimensions the demonstrations only ever set to their minimum or maximum (a
    gripper's open / close): predictions are snapped to the nearer of the two, after
    un-normalising (NormStats.snap_actions). Empty: every dimension as sampled."""
    replan_on_switch: list[int] = field(default_factory=list)
    """Action dimensions that switch something (a gripper's open / close): when the next queued
    action would put one of them on the other side of its range's midpoint than the action
    executed last, the action queue drops the rest of the chunk and replans from the current
    observation, unless the switch comes within the first replan_switch_age + 1 actions of its
    chunk. A queued action was decided from an observation up to n_action_steps steps old; a
    close decided that early lands where the arm was expected to be, not where it is. Empty
    (the default): every chunk runs its n_action_steps actions, as in the paper. The
    synchronous action queue only (select_action); AsyncPolicy refuses it."""
    replan_switch_age: int = 2
    """With replan_on_switch: the latest index in its chunk at which a switch runs without a
    replan (0: only a chunk's first action may switch). 0 makes a policy that samples "switch
    in a step or two" from the state just before the switch hesitate there, replanning at every
    step (LIBERO-Object: grasps and releases delayed past the episode's end)."""
    n_samples: int = 1
    """Chunks sampled per observation, each from its own noise, of which the one returned is
    their medoid (mode.diffusion.medoid: the least summed distance to the others, in normalised
    action units): a consensus that keeps a sample's own actions. 1 (the default): one sample,
    as in the paper. Costs n_samples times the denoiser's batch; not with real-time chunking.
    Measured on LIBERO-Object (the 15000-step checkpoint, 500 episodes): 8 samples lowered
    success from 0.85 to 0.82 (docs/RESULTS.md, inference settings)."""
    shift_pad: int = 4
    """DrQ random-shift padding in training (0 disables)."""
    rtc: str = "auto"
    """Real-time chunking's form: "inpaint" (the previous actions pinned with noise, any
    policy), "trained" (a denoiser trained with clean prefixes, MoDEConfig.rtc_prefix_steps >
    0) or "auto" (trained where the denoiser was, inpaint otherwise). mode.diffusion.rtc."""
    rtc_schedule: str = "hard"
    """Real-time chunking (predict_action_chunk with inference_delay and prev_chunk_left_over):
    how the previous chunk's remaining actions are pinned, "hard" (the first inference_delay
    actions exactly; default), "linear", "exp" or "ones" (mode.diffusion.rtc)."""
    rtc_horizon: int = 0
    """The soft schedules' horizon: how many leading actions of a new chunk follow the previous
    chunk at all (0: as many as are left over)."""
    state_norm: str = "mean_std"
    """How states (and goal states) are normalised: "mean_std" (mode's default) or "min_max"
    to [-1, 1] (LeRobot's diffusion-policy default for states). Actions are always min-max."""
    state_min_scale: float | None = None
    """The smallest normalisation scale of a state dimension (std for "mean_std", half-range
    for "min_max"); None keeps mode's floors (1e-4 and 5e-5). A larger floor, e.g. 0.01, keeps
    a dimension that barely moves in the demonstrations (a resting object's quaternion) from
    turning a small push at evaluation time into an input hundreds of std out."""
    format_version: int = FORMAT_VERSION

    def __post_init__(self) -> None:
        if isinstance(self.model, dict):
            self.model = config_from_dict(self.model)

        def fail(name: str, why: str) -> None:
            raise ValueError(f"PolicyConfig.{name}={getattr(self, name)!r}: {why}")

        check_ints(self, ("action_dim", "image_size", "task_dim", "steps", "n_action_steps",
                          "n_samples", "format_version"))
        check_ints(self, ("state_dim", "shift_pad", "rtc_horizon", "replan_switch_age"),
                   minimum=0)
        check_finite_numbers(self, ("sigma_min", "sigma_max"))
        try:                  # the sampler's own checks, at load time rather than first use
            get_sigmas(self.schedule, self.steps, self.sigma_min, self.sigma_max)
        except ValueError as e:
            raise ValueError(f"PolicyConfig: {e}") from None
        if self.goal not in GOALS:
            fail("goal", f"must be one of {GOALS}")
        if self.rtc_schedule not in RTC_SCHEDULES:
            fail("rtc_schedule", f"must be one of {RTC_SCHEDULES}")
        if self.rtc not in RTC_FORMS:
            fail("rtc", f"must be one of {RTC_FORMS}")
        if self.rtc == "trained" and not getattr(self.model, "rtc_prefix_steps", 0):
            fail("rtc", "needs a denoiser trained with prefixes (model.rtc_prefix_steps > 0)")
        if self.rtc_form == "trained" and self.rtc_schedule != "hard":
            fail("rtc_schedule", "the trained form pins a hard prefix; use 'hard' or "
                 "rtc='inpaint'")
        if self.state_norm not in STATE_NORMS:
            fail("state_norm", f"must be one of {STATE_NORMS}")
        if self.state_min_scale is not None:
            check_finite_numbers(self, ("state_min_scale",))
            if self.state_min_scale <= 0:
                fail("state_min_scale", "must be > 0 (or None for the defaults)")
        if self.state_key is None and not self.cameras:
            fail("cameras", "a policy needs a state or at least one camera")
        if self.resnet_depth not in (18, 50):
            fail("resnet_depth", "must be 18 or 50")
        if self.goal == "state" and self.state_key is None:
            fail("goal", "goal='state' needs a state_key")
        for name in ("binary_actions", "replan_on_switch"):
            dims = getattr(self, name)
            if (not isinstance(dims, list) or any(isinstance(d, bool) or not isinstance(d, int)
                                                  for d in dims) or len(set(dims)) != len(dims)
                    or any(not 0 <= d < self.action_dim for d in dims)):
                fail(name, f"must be a list of distinct action dimensions in "
                     f"[0, action_dim={self.action_dim})")
        if not 0 <= self.replan_switch_age < self.model.action_horizon:
            fail("replan_switch_age", f"must be in [0, action_horizon={self.model.action_horizon})")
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
    def rtc_form(self) -> str:
        """"inpaint" or "trained": the real-time chunking predict_action_chunk runs."""
        if self.rtc != "auto":
            return self.rtc
        return "trained" if getattr(self.model, "rtc_prefix_steps", 0) else "inpaint"

    @property
    def rtc_prefix_steps(self) -> int:
        """The longest prefix the trained form accepts (0 for inpainting: any)."""
        return getattr(self.model, "rtc_prefix_steps", 0) if self.rtc_form == "trained" else 0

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
