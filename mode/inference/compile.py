"""compile_cached: MoDE inference with the router removed and per-step constants folded.

For a fixed sampling schedule the route table gives every (step, layer) its experts and weights;
folds.py applies the exact folds and runs the blocks. The compiled object follows the
model's weights: when any parameter changes (an optimizer step, load_state_dict, an EMA swap) the
table, folds and packed weights are rebuilt before the next sampling.
"""

from __future__ import annotations

import warnings
from typing import Any, Callable, Protocol, runtime_checkable

import torch
from torch import Tensor

from ..diffusion import Inpaint, ddim_steps, get_sigmas
from ..diffusion.sampling import check_finite, check_finite_actions, check_noise
from ..nn import MoDE
from . import native
from .action_queue import ActionQueue
from .folds import CachedDenoiser, NativeCachedDenoiser, TorchCachedDenoiser
from .route_table import RouteTable, check_cacheable
from .precision import (PRECISIONS, TOLERANCE, check_tolerance, choose, certify_failure,
                        deviation, probe_conditioning, reference)
from .threads import ThreadGovernor

BACKENDS = ("native", "torch")
WEIGHT_FORMATS = ("float32", "bfloat16", "int8")
# The torch backend computes in its weights' dtype (PyTorch has no mixed path); int8 is native.
TORCH_DTYPES = {"float32": torch.float32, "bfloat16": torch.bfloat16}


COMPUTE = ("float32", "bfloat16", "int8")


def resolve_weights(weights: str | None, dtype: str | None, compute: str | None = None) -> str:
    """The weight format from `weights=` or its alias `dtype=`; when neither is given, the
    compute precision's own format ("float32" for the default compute)."""
    if weights is not None and dtype is not None and weights != dtype:
        raise ValueError(f"weights={weights!r} and dtype={dtype!r} disagree; dtype is an alias "
                         "of weights, give one")
    fmt = weights if weights is not None else dtype
    if fmt is None:
        fmt = compute if compute in ("bfloat16", "int8") else "float32"
    if fmt not in WEIGHT_FORMATS:
        raise ValueError(f"weights={fmt!r}: must be one of {list(WEIGHT_FORMATS)}")
    return fmt


def resolve_compute(compute: str | None, weights: str, backend: str) -> str:
    """The compute precision: native "float32" (default), "bfloat16" (bf16 weights) or "int8"
    (int8 weights, W8A8); the torch backend computes in its weights' dtype."""
    if backend == "torch":
        if compute not in (None, weights):
            raise ValueError(f"compute={compute!r}: backend 'torch' computes in its weights' "
                             f"dtype ({weights!r}); leave compute unset")
        return weights
    compute = "float32" if compute is None else compute
    if compute not in COMPUTE:
        raise ValueError(f"compute={compute!r}: must be one of {list(COMPUTE)}")
    if compute != "float32" and weights != compute:
        raise ValueError(f"compute={compute!r} needs weights={compute!r}, got "
                         f"weights={weights!r}")
    return compute


class CachedMoDE:
    """A MoDE model compiled for one sampling schedule; `.sample(cond, noise)` equals
    `mode.sample(model.eval(), cond, noise, ...)` with the same schedule.

    weights: the storage format of the weights, "float32", "bfloat16" or "int8" (`dtype` is an
    alias). backend "native": one native call per denoising step on weights packed once in that
    format (int8 with per-row scales), the folds baked in. compute (native): "float32" (default;
    activations and accumulation fp32 in every format), "bfloat16" (bf16 activations into
    VDPBF16PS / AMX, weights "bfloat16") or "int8" (W8A8: activations quantised per row, exact
    int32 sums on VNNI / AMX, weights "int8"); the last two round the activations, so they
    change the numerics: compile_cached's precision="auto" takes one only when its actions on a
    probe stay within the tolerance of float32 (mode.inference.precision). "torch": the same
    folded computation in PyTorch eager on weight views (the
    paper's cached MLP in PyTorch), computed in the weights' dtype (float32 or bfloat16; int8 is
    native only); its `denoiser` is an nn.Module that torch.compile can freeze.

    threads (native): "auto" runs the kernels on torch.get_num_threads() threads while the calling
    thread gets its CPU and on one while other processes starve it (mode.inference.threads); an int pins
    the count. The count never changes the result. The torch backend uses torch's threads.
    """

    def __init__(self, model: MoDE, steps: int = 10, schedule: str = "exponential",
                 sigma_min: float = 1e-3, sigma_max: float = 80.0, weights: str | None = None,
                 backend: str = "native", threads: int | str = "auto", dtype: str | None = None,
                 compute: str | None = None):
        check_cacheable(model)
        weights = resolve_weights(weights, dtype, compute)
        if backend not in BACKENDS:
            raise ValueError(f"backend={backend!r}: must be one of {BACKENDS}")
        self.compute = resolve_compute(compute, weights, backend)
        if backend == "native" and self.compute != "float32" and \
                native.dot_kernel(self.compute) == "generic":
            warnings.warn(f"compute={self.compute!r} runs on the scalar reference kernel on this "
                          f"CPU (kernel level {native.kernel_isa()!r}: no AVX2 or later for it), "
                          "which is slower than compute='float32'",
                          RuntimeWarning, stacklevel=3)
        if weights == "int8" and backend != "native":
            raise ValueError("weights='int8' (int8 weights, fp32 activations) runs on the native "
                             "backend only")
        if backend != "native" and threads != "auto":
            raise ValueError(f"threads={threads!r} applies to the native backend; backend "
                             "'torch' follows torch.set_num_threads")
        if next(model.parameters()).device.type != "cpu":
            raise ValueError("compile_cached targets the CPU; move the model with .cpu() first")
        self.model = model
        self.cfg = model.cfg
        self.weights = weights
        self.backend = backend
        self.schedule = (schedule, steps, sigma_min, sigma_max)
        self.sigmas = get_sigmas(schedule, steps, sigma_min, sigma_max)
        self.rebuilds = 0
        self.governor = ThreadGovernor(threads) if backend == "native" else None
        # Set by compile_cached: what precision="auto" measured, and the certify check.
        self.choice = None
        self.tolerance = TOLERANCE
        self.certify_pending = False
        self.certified: float | None = None
        self._build()

    def _weights_fingerprint(self) -> tuple:
        # _version bumps on every in-place write (optimizer step, load_state_dict's copy_);
        # data_ptr changes when a tensor's storage is swapped (EMA swap, .data = ...). Buffers
        # count too: a buffer a fold reads must rebuild the compiled object when it changes.
        tensors = [*self.model.parameters(), *self.model.buffers()]
        return tuple((t.data_ptr(), t._version) for t in tensors)

    def _build(self) -> None:
        self.table = RouteTable.build(self.model, self.sigmas)
        if self.backend == "native":
            self.denoiser: CachedDenoiser = NativeCachedDenoiser(self.model, self.table,
                                                                 self.weights, self.compute)
        else:
            self.denoiser = TorchCachedDenoiser(self.model, self.table,
                                                TORCH_DTYPES[self.weights])
        self.nbytes = getattr(self.denoiser, "nbytes", 0)   # bytes of packed native weights
        self._fingerprint = self._weights_fingerprint()

    def refresh(self) -> bool:
        """Rebuild the table and folds if the model's weights changed; True when rebuilt."""
        if self._weights_fingerprint() == self._fingerprint:
            return False
        self._build()
        self.rebuilds += 1
        return True

    @property
    def layers(self) -> list[Any]:
        """The native blocks (backend "native"), one callable per transformer block."""
        return getattr(self.denoiser, "native", [])

    def sample(self, cond: dict[str, Tensor], noise: Tensor, inpaint: Inpaint | None = None
               ) -> Tensor:
        """noise: standard normal [B, chunk, action_dim] -> actions [B, chunk, action_dim].
        NaN / inf in cond is a ValueError naming the key and batch index; non-finite actions
        are a FloatingPointError, never returned. `inpaint` pins a prefix of the chunk
        (real-time chunking, mode.diffusion.rtc): the routes are those of the step, as always.
        With compile_cached(certify=True) the first call is also checked against float32."""
        if self.certify_pending:
            return self._certified(cond, noise, inpaint)
        return self._sample(cond, noise, inpaint)

    def _sample(self, cond: dict[str, Tensor], noise: Tensor, inpaint: Inpaint | None
                ) -> Tensor:
        check_noise(self.cfg, noise)
        self.model.check_inputs(noise, torch.zeros(noise.shape[0]), cond)
        check_finite(cond)
        self.refresh()
        # The trained form of real-time chunking flags its clean prefix in the action tokens.
        prefix = inpaint.delay if inpaint is not None and inpaint.trained else 0
        with torch.inference_mode():
            cond_tokens = self.denoiser.cond_tokens(cond)
            return check_finite_actions(ddim_steps(
                lambda x, i: self._step(x, cond_tokens, i, prefix),
                noise * self.sigmas[0].item(), self.sigmas, inpaint))

    def _certified(self, cond: dict[str, Tensor], noise: Tensor, inpaint: Inpaint | None
                   ) -> Tensor:
        """_sample(), compared once with the float32 PyTorch sampler on the same inputs:
        ValueError beyond the tolerance (compile_cached(certify=True)); `certified` keeps the
        deviation measured."""
        out = self._sample(cond, noise, inpaint)
        name, steps, lo, hi = self.schedule
        ref = reference(self.model, (name, steps, lo, hi), cond, noise, inpaint)
        dev = deviation(out, ref)
        self.certified = dev
        if dev > self.tolerance:
            raise certify_failure(self.compute, dev, self.tolerance)
        self.certify_pending = False
        return out

    def _step(self, x: Tensor, cond_tokens: Tensor, i: int, prefix: int = 0) -> Tensor:
        """D(x; sigma_i) on the governor's thread count (native) or torch's (torch backend);
        `prefix` flagged clean actions first (trained real-time chunking)."""
        if self.governor is None:
            return self.denoiser(x, cond_tokens, i, prefix=prefix)
        with self.governor.measure() as n:
            return self.denoiser(x, cond_tokens, i, n, prefix=prefix)

    def __repr__(self) -> str:
        name, steps, lo, hi = self.schedule
        how = f", auto: {self.choice}" if self.choice is not None else ""
        return (f"CachedMoDE(schedule={name!r}, steps={steps}, sigma=[{lo}, {hi}], "
                f"weights={self.weights!r}, compute={self.compute!r}, backend={self.backend!r}"
                f"{how})")


@runtime_checkable
class ChunkPolicy(Protocol):
    """What compile_cached needs of a policy (MoDEPolicy has it): the denoiser, a config with
    the sampling settings (steps, schedule, sigma_min, sigma_max, n_action_steps), and
    predict_with(obs, noise, sampler), which encodes, samples with `sampler` and un-normalises."""

    model: Any
    config: Any

    def predict_with(self, obs: dict[str, Any], noise: Tensor | None,
                     sampler: Callable[..., Tensor], inference_delay: int = 0,
                     prev_chunk_left_over: Tensor | None = None) -> Tensor: ...


class CachedPolicy(ActionQueue):
    """compile_cached(policy): the policy's encoders with the cached denoiser `fast` (a
    CachedMoDE on the policy's own sampling schedule)."""

    def __init__(self, policy: ChunkPolicy, fast: CachedMoDE):
        self.policy = policy
        self.fast = fast
        self.n_action_steps = policy.config.n_action_steps
        self.replan_dims = tuple(policy.config.replan_on_switch)
        self.switch_age = policy.config.replan_switch_age
        self.reset()

    def __repr__(self) -> str:
        return f"CachedPolicy({self.fast!r})"

    @property
    def config(self) -> Any:
        """The policy's configuration (its sampling settings, chunk and action sizes)."""
        return self.policy.config

    def switch_midpoint(self, obs: dict[str, Any]) -> Tensor:
        """The policy's (ActionQueue's replan_on_switch)."""
        return self.policy.switch_midpoint(obs)

    def supports_rtc(self) -> bool:
        """Real-time chunking on the cached path, in the policy's form (see MoDEPolicy)."""
        return True

    def predict_action_chunk(self, obs: dict[str, Any], noise: Tensor | None = None,
                             inference_delay: int = 0,
                             prev_chunk_left_over: Tensor | None = None) -> Tensor:
        """The policy's predict_action_chunk through the cached model: the same arguments
        (LeRobot's real-time chunking ones included) and, for the same noise, the same actions
        to float tolerance."""
        return self.policy.predict_with(obs, noise, self.fast.sample,
                                        inference_delay=inference_delay,
                                        prev_chunk_left_over=prev_chunk_left_over)


def compile_cached(model: Any, steps: int | None = None, schedule: str | None = None,
                   sigma_min: float | None = None, sigma_max: float | None = None,
                   weights: str | None = None, backend: str = "native",
                   threads: int | str = "auto", dtype: str | None = None,
                   compute: str | None = None, precision: str | None = None,
                   certify: bool = False, tolerance: float = TOLERANCE) -> Any:
    """Precompute the experts of every denoising step and return a fast inference object.

    For a MoDE model: a CachedMoDE (schedule defaults: 10 steps, exponential, sigma in
    [1e-3, 80]). For a policy (a ChunkPolicy, e.g. MoDEPolicy): a CachedPolicy with the same
    predict_action_chunk / select_action, whose schedule defaults to the policy's own sampling
    settings. Raises NotCacheableError (a ValueError) for token routing and the baselines instead
    of silently falling back.

    `precision` is the one knob: "auto" (the default) takes the fastest compute this CPU has
    among "int8", "bfloat16" and "float32" whose actions on a probe of the model's inputs stay
    within `tolerance` of float32 (mode.inference.precision; the choice and its deviation are in
    `repr` and `.choice`, and logged); "float32", "bfloat16" or "int8" pick one. `weights` /
    `compute` (/ `dtype`, an alias of weights) are explicit overrides for benchmarks (see
    CachedMoDE), and giving them with `precision` is an error. `certify=True` compares the first
    real chunk with the float32 PyTorch sampler and raises ValueError beyond `tolerance`.
    """
    explicit = weights is not None or compute is not None or dtype is not None
    if precision is not None and explicit:
        raise ValueError(f"precision={precision!r} and weights/compute/dtype both given: "
                         "precision is the one knob; weights/compute are explicit overrides")
    if precision is not None and precision not in PRECISIONS:
        raise ValueError(f"precision={precision!r}: must be one of {list(PRECISIONS)}")
    tolerance = check_tolerance(tolerance)
    if precision is None:
        precision = "float32" if explicit or backend != "native" else "auto"
    if precision == "auto" and backend != "native":
        raise ValueError("precision='auto' chooses among the native kernels; with "
                         "backend='torch' give precision='float32' or 'bfloat16'")
    if not explicit and precision != "auto":
        weights, compute = precision, (None if backend != "native" else precision)
    weights = resolve_weights(weights, dtype, compute)
    is_policy = not isinstance(model, MoDE) and isinstance(model, ChunkPolicy)
    net = model.model if is_policy else model
    if is_policy:
        cfg = model.config
        steps = cfg.steps if steps is None else steps
        schedule, sigma_min, sigma_max = (schedule or cfg.schedule,
                                          cfg.sigma_min if sigma_min is None else sigma_min,
                                          cfg.sigma_max if sigma_max is None else sigma_max)
    sched = dict(steps=10 if steps is None else steps, schedule=schedule or "exponential",
                 sigma_min=1e-3 if sigma_min is None else sigma_min,
                 sigma_max=80.0 if sigma_max is None else sigma_max)
    choice = None
    if precision == "auto":
        check_cacheable(net)
        probe = getattr(model, "probe_conditioning", None) if is_policy else None
        cond = probe() if callable(probe) else probe_conditioning(net.cfg)
        fast, choice = choose(lambda c: CachedMoDE(net, **sched, weights=c, compute=c,
                                                   backend=backend, threads=threads),
                              net, tuple(sched[k] for k in ("schedule", "steps", "sigma_min",
                                                             "sigma_max")), cond, tolerance)
    else:
        fast = CachedMoDE(net, **sched, weights=weights, backend=backend, threads=threads,
                          compute=compute)
    fast.choice, fast.tolerance, fast.certify_pending = choice, tolerance, bool(certify)
    return CachedPolicy(model, fast) if is_policy else fast
