"""Type stub of the compiled one-start LM loop (`_lm_kernel.pyx`)."""

from wmps_acq.geometry import FloatArray, IntArray

def refine_one(
    p: FloatArray,
    normals: FloatArray,
    offsets: FloatArray,
    tangents: FloatArray,
    tangent_offsets: FloatArray,
    scale: FloatArray,
    revolution: IntArray,
    v: FloatArray,
    beta_v: FloatArray,
    R: FloatArray,
    T: FloatArray,
    q: FloatArray,
    r: FloatArray,
    lev: FloatArray,
    radius_mm: float,
    max_iter: int,
    lambda0: float,
    work: FloatArray,
    step_tol_mm: float,
    rounding_step_mm: float,
    lambda_min: float,
    lambda_max: float,
) -> tuple[float, bool, int]: ...
def weighted_system(
    q: FloatArray,
    normals: FloatArray,
    r: FloatArray,
    scale: FloatArray,
    revolution: IntArray,
    v: FloatArray,
    beta_v: FloatArray,
    work: FloatArray,
    c: FloatArray,
) -> None: ...
