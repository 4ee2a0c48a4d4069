"""Type stub of the compiled row checks (`_checks_kernel.pyx`)."""

from wmps_acq.geometry import FloatArray, IntArray

OK: int
RECEIVER_OUT_OF_RANGE: int
NOT_FINITE: int

def rows_defect(
    normals: FloatArray,
    offsets: FloatArray,
    tangents: FloatArray,
    pivots: FloatArray,
    sigma_theta_rad: FloatArray,
    time_s: FloatArray,
    receiver: IntArray,
    n_receivers: int,
) -> int: ...
