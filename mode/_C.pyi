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
