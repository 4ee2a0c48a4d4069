"""The three-point distance-plane method, exactly as the seed paper (Sec. 3.2, Eqs. 6-7).

Unknowns: the global coordinates of three receivers (9 numbers). Residuals: every
plane equation of those receivers (Eq. 6, ``P_gi1``, ``P_gi2``: mm) and the
distance constraints ``D_ij = |P_gi - P_gj|^2 - |P_oi - P_oj|^2`` (mm^2) for all
ordered pairs i != j, unweighted as in Eq. 7, minimised by Levenberg–Marquardt
(MINPACK, ``least_squares(method="lm")``) from the previous pose's points. The
pose is then Horn's from the three point pairs (equal weights).

Data requirement: a previous pose, and three non-collinear receivers each crossed
by >= 2 distinct planes (a fan seen twice in one cycle counts once; with more
receivers, the three spanning the largest triangle). Where Eq. 7 still leaves the
nine coordinates undetermined (its row-scaled Jacobian's condition above
`max_condition`), the pose is refused: LM ends somewhere along the free direction,
and the minimum-norm sensitivity would then report a confident covariance that
leaves that direction out.
The covariance is this estimator's own (first-order, `sensitivity`: Eq. 7's response
to its plane rows, then Horn's to the three points).
"""

from __future__ import annotations

from itertools import combinations

import numpy as np
from scipy.optimize import least_squares

from wmps_acq.geometry import FloatArray, PlaneSet
from wmps_acq.solvers.common import collinear_reason, distinct_planes, pose_on_rows
from wmps_acq.solvers.horn import horn, horn_sensitivity
from wmps_acq.solvers.model import MAX_CONDITION, lever
from wmps_acq.solvers.result import Insufficient, PoseSolution
from wmps_acq.solvers.sensitivity import angle_covariance, row_sensitivity

METHOD = "three_point"
_PAIRS = [(i, j) for i in range(3) for j in range(3) if i != j]


def _pick_three(planes: PlaneSet, receivers_obj_mm: FloatArray) -> list[int] | None:
    ids, counts = distinct_planes(planes)  # a fan seen twice is one plane, not two
    cand = [int(i) for i in ids[counts >= 2]]
    best, area = None, 0.0
    for tri in combinations(cand, 3):
        a, b, c = receivers_obj_mm[list(tri)]
        tri_area = float(np.linalg.norm(np.cross(b - a, c - a)))
        if tri_area > area:
            best, area = list(tri), tri_area
    return best


def _conditioning(J: FloatArray) -> float:
    """Condition of Eq. 7's Jacobian with each row scaled to unit norm (plane rows are
    unitless, distance rows in mm): how much worse its worst-determined combination of
    the nine coordinates is than its best, whatever the rows' units."""
    sv = np.linalg.svd(J / np.linalg.norm(J, axis=1, keepdims=True), compute_uv=False)
    return float(sv[0] / sv[-1]) if sv[-1] > 0.0 else np.inf


def solve_three_point(
    planes: PlaneSet,
    receivers_obj_mm: FloatArray,
    *,
    prior: PoseSolution | None,
    max_condition: float = MAX_CONDITION,
) -> PoseSolution | Insufficient:
    """Eqs. 6-7 by LM from the prior's points, then Horn; refused where they leave the
    points undetermined (condition above ``max_condition``)."""
    if prior is None:
        return Insufficient(METHOD, "needs a previous pose as its initial value (paper Sec. 3.2)")
    tri = _pick_three(planes, receivers_obj_mm)
    if tri is None:
        return Insufficient(
            METHOD, "needs 3 non-collinear receivers crossed by >= 2 distinct planes each"
        )
    reason = collinear_reason(receivers_obj_mm, np.array(tri))
    if reason is not None:
        return Insufficient(METHOD, reason)
    rows = np.flatnonzero(np.isin(planes.receiver, tri))
    sub = planes.select(rows)
    slot = np.searchsorted(np.array(tri), sub.receiver)  # which of the 3 points each row is
    p = receivers_obj_mm[tri]
    L2 = np.array([np.sum((p[i] - p[j]) ** 2) for i, j in _PAIRS])
    n_rows = len(sub)

    def fun(x: FloatArray) -> FloatArray:
        X = x.reshape(3, 3)
        plane = np.einsum("ij,ij->i", sub.normals, X[slot]) + sub.offsets
        dist = np.array([np.sum((X[i] - X[j]) ** 2) for i, j in _PAIRS]) - L2
        return np.concatenate([plane, dist])

    def jac(x: FloatArray) -> FloatArray:
        X = x.reshape(3, 3)
        J = np.zeros((n_rows + len(_PAIRS), 9))
        for k in range(n_rows):
            J[k, 3 * slot[k]: 3 * slot[k] + 3] = sub.normals[k]
        for m, (i, j) in enumerate(_PAIRS):
            J[n_rows + m, 3 * i: 3 * i + 3] = 2 * (X[i] - X[j])
            J[n_rows + m, 3 * j: 3 * j + 3] = -2 * (X[i] - X[j])
        return J

    x0 = (p @ prior.R_obj2glob.T + prior.T_obj2glob_mm).ravel()
    fit = least_squares(fun, x0, jac=jac, method="lm", xtol=1e-15, ftol=1e-15, gtol=1e-15)
    if not fit.success:
        return Insufficient(METHOD, f"Levenberg-Marquardt did not converge: {fit.message}")
    J = jac(fit.x)
    condition = _conditioning(J)
    if not condition <= max_condition:
        return Insufficient(
            METHOD,
            f"Eqs. 6-7 leave the three points undetermined (condition {condition:.3g} > "
            f"{max_condition:.3g}): too few distinct planes, or planes nearly parallel",
        )
    X = fit.x.reshape(3, 3)
    R, T = horn(p, X, np.ones(3))
    sensitivity = horn_sensitivity(R, T, p, np.ones(3)) @ row_sensitivity(J, n_rows)
    cov = angle_covariance(sensitivity, sub, lever(sub, X[slot]))
    return pose_on_rows(METHOD, R, T, sensitivity, cov, planes, rows, receivers_obj_mm)
