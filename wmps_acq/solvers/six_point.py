"""The six-point multiplane method, exactly as the seed paper (Sec. 3.3, Eqs. 9-11).

Eq. 9's linear solution for the 12 unknowns (r1..r9, tx, ty, tz) starts a
Levenberg–Marquardt minimisation (MINPACK) of Eq. 11: the plane residuals (mm)
plus ``M`` times the squared orthonormality defects f1..f6 of Eq. 10 (the
penalty factor ``M`` is a parameter, in mm^2). The result is only approximately
orthonormal; the reported rotation is its nearest rotation (SVD), as the pose
payload needs a rotation.

Data requirement: >= 12 plane equations (the paper: six receivers, both planes
of one transmitter each) and a usable Eq. 9: planes of >= 2 transmitters and a
column-scaled condition number at most ``max_condition``. With one transmitter
every plane passes within delta_d of its origin, so Eq. 9 is singular but for
delta_d (condition ~2e7 scaled, ~1e10 raw): measured noise then masks the
near-singularity in the condition number while the linear start is still wrong,
hence the structural test.
The covariance is this estimator's own (first-order, penalty included).

Two checks the paper does not state keep a wrong minimum from being published.
Eq. 10 holds for a reflection (det -1) as well as for a rotation, and with
receivers close to one plane of the object frame (the seed target's 1, 2, 4
and 6 lie in z_o = 0) the linear start often lies nearer the reflection, where
the minimisation then ends: 60 of 200 noisy cycles of those four receivers did,
each 85-180 degrees off, fitting its planes to 100-290 mm. The minimisation is
then restarted from the nearest rotation (which found the true pose in all 60),
and a fit that still is a reflection is refused. And the plane residuals must
be consistent with the noise model (the chi2 gate of the other estimators):
the method's own covariance says nothing about a fit that missed.
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import OptimizeResult, least_squares

from wmps_acq.geometry import FloatArray, PlaneSet
from wmps_acq.solvers.common import (
    collinear_reason,
    inconsistency,
    pose_on_rows,
    project_to_so3,
)
from wmps_acq.solvers.model import (
    MAX_CONDITION,
    lever,
)
from wmps_acq.solvers.result import Insufficient, PoseSolution
from wmps_acq.solvers.sensitivity import angle_covariance, row_sensitivity
from wmps_acq.solvers.six_point_linear import eq9_system, linear_pose

METHOD = "six_point"
#: Default penalty factor M of Eq. 11 (mm^2): f_j errors of 1e-5 then weigh like ~0.01 mm.
DEFAULT_PENALTY = 1e6
_ROWS = (0, 1, 2, 0, 0, 1)
_COLS = (0, 1, 2, 1, 2, 2)


def _defects(Rm: FloatArray) -> FloatArray:
    """Eq. 10: f1..f3 = |row|^2 - 1, f4..f6 = row dot products."""
    G = Rm @ Rm.T - np.eye(3)
    out: FloatArray = G[_ROWS, _COLS]
    return out


def _defects_jacobian(Rm: FloatArray) -> FloatArray:
    J = np.zeros((6, 9))
    for m, (a, b) in enumerate(zip(_ROWS, _COLS, strict=True)):
        J[m, 3 * a: 3 * a + 3] += Rm[b]
        J[m, 3 * b: 3 * b + 3] += Rm[a]
    return J


def solve_six_point(
    planes: PlaneSet,
    receivers_obj_mm: FloatArray,
    *,
    penalty: float = DEFAULT_PENALTY,
    max_condition: float = MAX_CONDITION,
) -> PoseSolution | Insufficient:
    """Eq. 9 linear start, then Eq. 11 by LM with penalty factor ``penalty``."""
    reason = collinear_reason(receivers_obj_mm, np.unique(planes.receiver))
    if reason is not None:
        return Insufficient(METHOD, reason)
    if len(planes) < 12:
        return Insufficient(METHOD, f"{len(planes)} plane(s): Eq. 9 needs >= 12 for 12 unknowns")
    lin = linear_pose(planes, receivers_obj_mm)
    if lin is None:
        return Insufficient(
            METHOD,
            "Eq. 9 has a column of zeros: the receivers used share a zero coordinate in the "
            "object frame (e.g. all at z_o = 0), so a column of the rotation is not observed",
        )
    R_lin, T_lin, condition = lin
    if np.unique(planes.transmitter).size < 2 or not condition <= max_condition:
        return Insufficient(
            METHOD,
            f"Eq. 9 is ill-conditioned (condition {condition:.3g} > {max_condition:.3g}): "
            "its linear start cannot be trusted (e.g. all planes from one transmitter)",
        )
    A, b = eq9_system(planes, receivers_obj_mm)
    n = len(planes)
    root_m = float(np.sqrt(penalty))

    def fun(x: FloatArray) -> FloatArray:
        return np.concatenate([A @ x - b, root_m * _defects(x[:9].reshape(3, 3))])

    def jac(x: FloatArray) -> FloatArray:
        J = np.zeros((n + 6, 12))
        J[:n] = A
        J[n:, :9] = root_m * _defects_jacobian(x[:9].reshape(3, 3))
        return J

    def minimise(R0: FloatArray, T0: FloatArray) -> OptimizeResult:
        x0 = np.concatenate([R0.ravel(), T0])
        return least_squares(fun, x0, jac=jac, method="lm", xtol=1e-15, ftol=1e-15, gtol=1e-15)

    fit = minimise(R_lin, T_lin)
    Rm = fit.x[:9].reshape(3, 3)
    R = project_to_so3(Rm)
    if fit.success and R is not None and np.linalg.det(Rm) < 0:  # a reflection: try again
        fit = minimise(R, fit.x[9:])
        Rm = fit.x[:9].reshape(3, 3)
        R = project_to_so3(Rm)
    if not fit.success or R is None:
        return Insufficient(METHOD, f"Levenberg-Marquardt did not converge: {fit.message}")
    if np.linalg.det(Rm) < 0:
        return Insufficient(METHOD, "the fit of Eqs. 9-11 is a reflection (det -1), no rotation")
    T = fit.x[9:]
    refused = inconsistency(METHOD, planes, receivers_obj_mm, R, T)
    if refused is not None:
        return refused
    p_rows = receivers_obj_mm[planes.receiver]
    sensitivity = _to_pose(Rm) @ row_sensitivity(jac(fit.x), n)
    cov = angle_covariance(sensitivity, planes, lever(planes, p_rows @ Rm.T + T))
    return pose_on_rows(METHOD, R, T, sensitivity, cov, planes, np.arange(n), receivers_obj_mm)


def _to_pose(Rm: FloatArray) -> FloatArray:
    """``d (w, T) / d (r1..r9, t)`` (6, 12): ``[w]x = skew(dR R^T)``, the projection's
    first order."""
    L = np.zeros((6, 12))
    for k in range(9):
        dR = np.zeros(9)
        dR[k] = 1.0
        S = dR.reshape(3, 3) @ Rm.T
        K = 0.5 * (S - S.T)
        L[:3, k] = (K[2, 1], K[0, 2], K[1, 0])
    L[3:, 9:] = np.eye(3)
    return L
