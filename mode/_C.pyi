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

class PackedLinear:
    def __init__(self, weight: npt.NDArray[np.float32], dtype: str = "float32") -> None: ...
    def forward(
        self, x: npt.NDArray[np.float32], bias: npt.NDArray[np.float32] | None = None,
        num_threads: int = 0,
    ) -> npt.NDArray[np.float32]: ...
    @property
    def shape(self) -> tuple[int, int]: ...
    @property
    def dtype(self) -> str: ...
    @property
    def nbytes(self) -> int: ...

class PackedExperts:
    def __init__(
        self, w_in: npt.NDArray[np.float32], b_in: npt.NDArray[np.float32],
        w_out: npt.NDArray[np.float32], dtype: str = "float32",
    ) -> None: ...
    def forward(
        self, x: npt.NDArray[np.float32], ids: npt.NDArray[np.int64],
        weights: npt.NDArray[np.float32], num_threads: int = 0,
    ) -> npt.NDArray[np.float32]: ...
    n_experts: int
    dim: int
    hidden: int
    dtype: str
    nbytes: int
