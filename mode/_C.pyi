"""Type stub for mode's native module (see csrc/bindings.cpp)."""

import numpy as np
import numpy.typing as npt

def build_info() -> dict[str, str]: ...
def swiglu_experts_ref(
    x: npt.NDArray[np.float32],
    w_in: npt.NDArray[np.float32],
    b_in: npt.NDArray[np.float32],
    w_out: npt.NDArray[np.float32],
    ids: npt.NDArray[np.int64],
    weights: npt.NDArray[np.float32],
    num_threads: int = 0,
) -> npt.NDArray[np.float32]: ...
def kernel_isa() -> str: ...
def set_kernel_isa(isa: str) -> None: ...
def available_isas() -> list[str]: ...
def compiled_isas() -> list[str]: ...
def dot_kernel(compute: str) -> str: ...
def available_dot_kernels(compute: str) -> list[str]: ...
def set_dot_kernel(compute: str, name: str) -> None: ...
def peak_rate(mix: str, iterations: int, num_threads: int = 0) -> dict[str, float]: ...
def peak_checksum(mix: str, iterations: int, threads: int) -> float: ...
def peak_mixes() -> list[str]: ...

class PackedLinear:
    def __init__(
        self, weight: npt.NDArray[np.float32], dtype: str = "float32", compute: str = "float32",
    ) -> None: ...
    def forward(
        self, x: npt.NDArray[np.float32], bias: npt.NDArray[np.float32] | None = None,
        num_threads: int = 0,
    ) -> npt.NDArray[np.float32]: ...
    @property
    def shape(self) -> tuple[int, int]: ...
    @property
    def dtype(self) -> str: ...
    @property
    def layout(self) -> str: ...
    @property
    def kernel(self) -> str: ...
    @property
    def nbytes(self) -> int: ...

class PackedExperts:
    def __init__(
        self, w_in: npt.NDArray[np.float32], b_in: npt.NDArray[np.float32],
        w_out: npt.NDArray[np.float32], dtype: str = "float32", compute: str = "float32",
    ) -> None: ...
    def forward(
        self, x: npt.NDArray[np.float32], ids: npt.NDArray[np.int64],
        weights: npt.NDArray[np.float32], num_threads: int = 0,
    ) -> npt.NDArray[np.float32]: ...
    n_experts: int
    dim: int
    hidden: int
    dtype: str
    kernel: str
    nbytes: int

class CachedBlock:
    def __init__(
        self, qkv_w: npt.NDArray[np.float32], proj_w: npt.NDArray[np.float32],
        experts: tuple[npt.NDArray[np.float32], npt.NDArray[np.float32], npt.NDArray[np.float32]],
        shared: tuple[npt.NDArray[np.float32], npt.NDArray[np.float32], npt.NDArray[np.float32]] | None,
        q_gain: npt.NDArray[np.float32], k_gain: npt.NDArray[np.float32],
        attn_gain: npt.NDArray[np.float32], qkv_bias: npt.NDArray[np.float32],
        mlp_gain: npt.NDArray[np.float32], mlp_shift: npt.NDArray[np.float32] | None,
        ids: npt.NDArray[np.int64], weights: npt.NDArray[np.float32], n_heads: int, eps: float,
        prenorm: bool, dtype: str = "float32", compute: str = "float32",
    ) -> None: ...
    def forward(
        self, h: npt.NDArray[np.float32], batch: int, tokens: int, step: int, num_threads: int = 0,
    ) -> None: ...
    steps: int
    kernel: str
    nbytes: int

class DenoiserStep:
    def __init__(
        self, blocks: list[CachedBlock], action_w: npt.NDArray[np.float32],
        head_w: npt.NDArray[np.float32], head_b: npt.NDArray[np.float32],
        noise_token: npt.NDArray[np.float32] | None, action_pos: npt.NDArray[np.float32],
        norm_gain: npt.NDArray[np.float32], c_skip: npt.NDArray[np.float32],
        c_out: npt.NDArray[np.float32], c_in: npt.NDArray[np.float32], n_cond: int, eps: float,
    ) -> None: ...
    def forward(
        self, x: npt.NDArray[np.float32], cond: npt.NDArray[np.float32], step: int,
        num_threads: int = 0,
    ) -> npt.NDArray[np.float32]: ...
    steps: int
    tokens: int
    nbytes: int
