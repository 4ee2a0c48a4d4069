"""Type stub of the compiled crossing-to-plane loop (`_planes_kernel.pyx`)."""

import numpy as np
from numpy.typing import NDArray

from wmps_acq.geometry import FloatArray, IntArray

def crossing_planes(
    tx_row: IntArray,
    receiver: IntArray,
    t_sync_s: FloatArray,
    dt1_s: FloatArray,
    dt2_s: FloatArray,
    period_s: FloatArray,
    valid1: NDArray[np.uint8],
    valid2: NDArray[np.uint8],
    weak: NDArray[np.uint8],
    period_change_rms: FloatArray,
    normals_tx: FloatArray,
    offsets_tx: FloatArray,
    R_tx2glob: FloatArray,
    T_tx2glob_mm: FloatArray,
    omega_nominal_rad_s: FloatArray,
    sigma_theta_rad: float,
    weak_factor: float,
    shared_per_theta: float,
    measured_jitter: bool,
    same_revolution_s: float,
    normals: FloatArray,
    offsets: FloatArray,
    tangents: FloatArray,
    pivots: FloatArray,
    out_receiver: IntArray,
    out_tx_row: IntArray,
    out_plane: IntArray,
    time_s: FloatArray,
    sigma: FloatArray,
    shared: FloatArray,
    own: FloatArray,
    revolution: IntArray,
) -> tuple[int, int, int, bool]: ...
def planes_per_receiver(
    receiver: IntArray, transmitter: IntArray, rows: IntArray
) -> dict[int, dict[int, int]]: ...
