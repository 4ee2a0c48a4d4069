"""Type stub of the compiled tracker arithmetic (`_motion_kernel.pyx`)."""

from wmps_acq.geometry import FloatArray

def process_noise_into(dt: float, q_lin: float, q_rot: float, Q: FloatArray) -> None: ...
def predict_into(
    R: FloatArray,
    x: FloatArray,
    deriv: FloatArray,
    cov: FloatArray,
    dt: float,
    q_lin: float,
    q_rot: float,
    R_out: FloatArray,
    x_out: FloatArray,
    deriv_out: FloatArray,
    cov_out: FloatArray,
) -> None: ...
def pose_update_into(
    R: FloatArray,
    x: FloatArray,
    deriv: FloatArray,
    cov: FloatArray,
    R_m: FloatArray,
    T_m: FloatArray,
    cov_m: FloatArray,
    centre: FloatArray,
    R_out: FloatArray,
    x_out: FloatArray,
    deriv_out: FloatArray,
    cov_out: FloatArray,
) -> bool: ...
def shift_chi2(errors: FloatArray, covs: FloatArray, split: int) -> float: ...
def linearise_into(
    time_s: FloatArray,
    t_s: float,
    deriv: FloatArray,
    R: FloatArray,
    x: FloatArray,
    p_centred: FloatArray,
    normals: FloatArray,
    offsets: FloatArray,
    tangents: FloatArray,
    pivots: FloatArray,
    sigma_theta_rad: FloatArray,
    q: FloatArray,
    r: FloatArray,
    s: FloatArray,
    lev: FloatArray,
    J: FloatArray,
) -> None: ...
def rotation_vector(R: FloatArray) -> tuple[float, float, float]: ...
