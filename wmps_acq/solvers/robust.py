"""Robust M-estimation against outlier crossings (reflections), on the LM hot path.

Iteratively reweighted least squares: at the current pose each residual in
sigma units z gets the weight ``rho'(z^2 / c^2)`` of the chosen loss (scipy's
conventions: ``soft_l1`` rho(s) = 2 (sqrt(1 + s) - 1), ``cauchy`` rho(s) = ln(1 + s),
c the scale in sigma), i.e. its sigma is inflated by ``1 / sqrt(weight)``, and one
`lm.refine` pass solves the reweighted problem. The fixed point is a stationary
point of ``sum c^2 rho(z^2 / c^2)``, the objective `reference.reference_fit`
hands to ``least_squares(loss=...)``, which the tests compare.
"""

from __future__ import annotations

import numpy as np

from wmps_acq.geometry import FloatArray
from wmps_acq.solvers.lm import Rows, refine

LOSSES = ("soft_l1", "cauchy")
_MAX_PASSES = 30
_POSE_TOL_MM = 1e-7


def loss_weights(z: FloatArray, loss: str, scale: float) -> FloatArray:
    """IRLS weights ``rho'(s)`` with ``s = (z / scale)^2`` for residuals z in sigma units."""
    s = (z / scale) ** 2
    if loss == "soft_l1":
        out: FloatArray = 1.0 / np.sqrt(1.0 + s)
    elif loss == "cauchy":
        out = 1.0 / (1.0 + s)
    else:
        raise ValueError(f"unknown robust loss {loss!r}; choose one of {LOSSES}")
    return out


def robust_cost(z: FloatArray, loss: str, scale: float) -> FloatArray:
    """``sum c^2 rho(z^2 / c^2)`` over the last axis (compares start poses)."""
    s = (z / scale) ** 2
    rho = 2.0 * (np.sqrt(1.0 + s) - 1.0) if loss == "soft_l1" else np.log1p(s)
    out: FloatArray = scale**2 * np.sum(rho, axis=-1)
    return out


def irls(
    rows: Rows,
    R: FloatArray,
    T: FloatArray,
    *,
    radius_mm: float,
    loss: str,
    scale: float,
    z_tol: float | None = None,
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Robust pose from ``(R, T)``; returns ``(R, T, z)`` with z the residuals in sigma.

    Without ``z_tol`` the passes run to the fixed point (every receiver still by
    less than 1e-7 mm). With it they stop once a pass moves no receiver by more
    than ``z_tol`` of the smallest row sigma, so that no z changes by more than
    ``z_tol`` any more: enough to tell outliers from inliers, which is all a
    caller that re-fits the inliers needs (IRLS converges linearly: the last
    passes to 1e-7 mm are most of its cost).
    """
    tol = _POSE_TOL_MM
    for k in range(_MAX_PASSES):
        _, r, lev = rows.evaluate(R[None], T[None])
        s = rows.sigma(lev)[0]
        if k == 0 and z_tol is not None:
            tol = max(tol, z_tol * float(s.min()))
        z = r[0] / s
        w = loss_weights(z, loss, scale)
        fit = refine(rows, R[None], T[None], radius_mm=radius_mm, sigma=s / np.sqrt(w))
        c = rows.p @ R.T + T
        moved = float(np.max(np.linalg.norm(rows.p @ fit.R[0].T + fit.T[0] - c, axis=1)))
        R, T = fit.R[0], fit.T[0]
        if moved < tol:
            break
    _, r, lev = rows.evaluate(R[None], T[None])
    return R, T, r[0] / rows.sigma(lev)[0]
