"""First-order response of a paper method's pose to its plane rows, and what it gives.

The paper's methods minimise ``|f(x)|^2`` where the plane rows of f are the
residuals ``r_k = n_k . X_k + d_k`` (mm). Whatever moves a plane moves its row's
residual: a scan-angle error by ``t_k . (X_k - o_k)`` per radian (the lever), a
transmitter's calibration error by its own derivative (`calibration_error`). At the
minimum an offset ``dr`` of the plane rows moves the unknowns by
``dx = -(J^T J)^-1 J^T [dr; 0]``, so one sensitivity per method, mapped to the pose
(`PoseSolution.row_sensitivity`, the covariance's order), carries both into the pose.

``cov = H L C_theta L H^T`` is then the scan-angle covariance, ``L`` the levers and
``C_theta`` the angles' covariance: diagonal where every crossing's noise is its own,
with the shared error of a revolution where the planes say so
(`revolution_noise.angle_error_covariance`; the methods still weigh the crossings as
independent, as the paper does, but their reported uncertainty is what that
estimator gives under the true noise). This is the honest uncertainty of *that*
estimator (penalty terms included), not the Cramér–Rao bound.
"""

from __future__ import annotations

import numpy as np

from wmps_acq.geometry import FloatArray, PlaneSet
from wmps_acq.revolution_noise import angle_error_covariance


def row_sensitivity(J: FloatArray, n_rows: int) -> FloatArray:
    """``dx / dr`` (P, n_rows) of the unknowns of a least-squares estimate with residual
    Jacobian ``J`` (K, P) at its minimum, to an offset of each of its first ``n_rows``
    residuals (the plane rows; the others, penalties or constraints, held)."""
    offsets = np.zeros((J.shape[0], n_rows))
    offsets[np.arange(n_rows), np.arange(n_rows)] = -1.0
    out: FloatArray = np.asarray(np.linalg.lstsq(J, offsets, rcond=None)[0], dtype=np.float64)
    return out


def angle_covariance(sensitivity: FloatArray, planes: PlaneSet, lever_mm: FloatArray) -> FloatArray:
    """The covariance from the scan-angle noise of an estimate whose response to its rows
    ``planes`` is ``sensitivity`` (P, n), the rows' levers at the estimate ``lever_mm``."""
    return angle_error_covariance(sensitivity * lever_mm, planes.sigma_theta_rad, planes.jitter)
