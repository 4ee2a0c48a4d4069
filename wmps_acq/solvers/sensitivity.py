"""First-order covariance of a least-squares estimator's unknowns from the scan-angle noise.

The paper's methods minimise ``|f(x; theta)|^2`` where only the plane rows of f
depend on the scan angles (``d f_k / d theta_k = t_k . (x_k - o_k)``, the lever).
At the minimum, ``dx = -(J^T J)^-1 J^T F_theta dtheta``, hence
``cov(x) = G C_theta G^T``, with ``C_theta`` the scan angles' covariance: diagonal
where every crossing's noise is its own, with the shared error of a revolution
where the planes say so (`revolution_noise.angle_error_covariance`; the methods
still weigh the crossings as independent, as the paper does, but their reported
uncertainty is what that estimator gives under the true noise). This is the honest
uncertainty of *that* estimator (penalty terms included), not the Cramér–Rao bound.
"""

from __future__ import annotations

import numpy as np

from wmps_acq.geometry import FloatArray, PlaneSet
from wmps_acq.revolution_noise import angle_error_covariance


def estimator_covariance(J: FloatArray, planes: PlaneSet, lever_mm: FloatArray) -> FloatArray:
    """cov(x) for residual Jacobian ``J`` (K, P) whose first ``len(planes)`` rows are the
    plane rows of ``planes``, whose levers at the solution are ``lever_mm``."""
    n = len(planes)
    F = np.zeros((J.shape[0], n))
    F[np.arange(n), np.arange(n)] = lever_mm
    G = np.asarray(np.linalg.lstsq(J, F, rcond=None)[0], dtype=np.float64)  # (J^T J)^-1 J^T F
    return angle_error_covariance(G, planes.sigma_theta_rad, planes.jitter)
