"""The all-planes fit by `scipy.optimize.least_squares`: reference and robust path.

The same weighted problem as one call of the hot path (`lm.refine`): residual
``r_k / sigma_k`` with ``sigma_k`` the a-priori sigma at the START pose, held
fixed, and the pose perturbed as ``R = exp([w]x) R0`` about the centroid ``c0`` of
the start. Where rows share a revolution's noise (``planes.jitter``) the residuals
are whitened with the Cholesky factor of their dense covariance instead (the
generalised least-squares problem). With ``loss="soft_l1"`` or ``"cauchy"``
(``f_scale`` in units of sigma) it is the robust estimator that down-weights
outlier crossings (e.g. reflections).
"""

from __future__ import annotations

import numpy as np
from scipy.linalg import solve_triangular
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from wmps_acq.geometry import FloatArray, PlaneSet
from wmps_acq.revolution_noise import RevolutionJitter
from wmps_acq.solvers.model import lever, residuals, sigma_mm


def _pose(x: FloatArray, R0: FloatArray, T0: FloatArray, c0: FloatArray) -> tuple[
    FloatArray, FloatArray
]:
    E = Rotation.from_rotvec(x[:3]).as_matrix()
    return E @ R0, E @ (T0 - c0) + c0 + x[3:]


def reference_fit(
    planes: PlaneSet,
    p_rows: FloatArray,
    R0: FloatArray,
    T0: FloatArray,
    *,
    radius_mm: float,
    loss: str = "linear",
    f_scale: float = 1.0,
) -> tuple[FloatArray, FloatArray]:
    """Refine one pose ``(R0, T0)``; returns the fitted ``(R, T)``."""
    scale = np.array([1.0 / radius_mm] * 3 + [1.0] * 3)
    q0 = p_rows @ R0.T + T0
    s0 = sigma_mm(planes, q0)
    c0 = q0.mean(axis=0)
    # Rows sharing a revolution's noise: whiten by the Cholesky factor of their dense
    # covariance at the start (own part + lever * shared part, fully correlated within a
    # revolution), independently of the rank-one whitening of the hot path.
    L = None
    if planes.jitter is not None:
        L = np.linalg.cholesky(dense_covariance(planes.jitter, lever(planes, q0), s0))

    def fun(x: FloatArray) -> FloatArray:
        Rx, Tx = _pose(x, R0, T0, c0)
        r = residuals(planes, p_rows @ Rx.T + Tx)
        out: FloatArray = r / s0 if L is None else solve_triangular(L, r, lower=True)
        return out

    fit = least_squares(
        fun, np.zeros(6), jac="3-point", method="trf", loss=loss, f_scale=f_scale,
        x_scale=scale, xtol=1e-15, ftol=1e-15, gtol=1e-15, max_nfev=500,
    )
    return _pose(fit.x, R0, T0, c0)


def dense_covariance(
    jitter: RevolutionJitter, lever_mm: FloatArray, sigma_mm: FloatArray
) -> FloatArray:
    """The rows' covariance (N, N), mm^2, built entry by entry: the marginal sigmas
    ``sigma_mm`` on the diagonal, the shared parts ``u = lever * shared`` fully correlated
    within each revolution (what `revolution_noise` whitens in rank-one form)."""
    u = lever_mm * jitter.shared_rad
    same = jitter.revolution[:, None] == jitter.revolution[None, :]
    out: FloatArray = np.diag(sigma_mm * sigma_mm - u * u) + np.outer(u, u) * same
    return out
