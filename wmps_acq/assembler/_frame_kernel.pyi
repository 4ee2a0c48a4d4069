"""Type stub of the compiled cycle-to-frame conversion (`_frame_kernel.pyx`)."""

from typing import Any

import numpy as np
from numpy.typing import NDArray

from wmps_acq.geometry import FloatArray, IntArray

def frame_arrays(
    rows: list[tuple[Any, ...]],
    receiver: IntArray,
    transmitter: IntArray,
    t_sync_s: FloatArray,
    dt1_s: FloatArray,
    dt2_s: FloatArray,
    period_s: FloatArray,
    valid1: NDArray[np.uint8],
    valid2: NDArray[np.uint8],
    weak: NDArray[np.uint8],
    quality: NDArray[np.uint8],
    period_change_rms: FloatArray,
) -> int: ...
