"""Type stub of the compiled covariance and conditioning (`_information_kernel.pyx`)."""

from wmps_acq.geometry import FloatArray

def information_into(
    Jw: FloatArray,
    lever_arm: FloatArray,
    radius_mm: float,
    covariance: FloatArray,
    covariance_centred: FloatArray,
) -> float: ...
def scaled_condition(information: FloatArray, radius_mm: float) -> float: ...
def contract_into(
    covariance_centred: FloatArray, lever_arm: FloatArray, out: FloatArray
) -> None: ...
def worst_deleted_z(Jw: FloatArray, z: FloatArray, cov: FloatArray) -> float: ...
