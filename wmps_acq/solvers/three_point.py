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

Checks the paper does not state, which leave its pose unchanged where it is right.
With two planes per receiver Eq. 7 has several exact roots, and LM from a prior the
body moved away from (hidden, then seen again) ends at any of them: published at a
tight covariance, a wrong root became the next cycle's prior (60 mm / 17 deg off at a
stated 0.28 mm after a hidden 300 mm / 30 deg move, every cycle). So with fewer than
`LOW_REDUNDANCY_PLANES` distinct planes the roots of the rows are compared
(`all_planes.root_for_prior`): the prior must pick one by `ROOT_MARGIN`, else the
cycle is refused; if LM went to another, Eq. 7 is solved again from the picked root.
Every pose must pass the chi2 gate of the other methods on its rows
(`common.inconsistency`) and have the covariance of a determined pose
(`common.undetermined_pose`): the conditioning test is relative, and near a fold of
the roots it passed poses stated to 1.3 m / 1173 deg.
"""

from __future__ import annotations

from dataclasses import dataclass
from itertools import combinations

import numpy as np
from scipy.optimize import least_squares

from wmps_acq.geometry import FloatArray, IntArray, PlaneSet
from wmps_acq.solvers.all_planes import (
    LOW_REDUNDANCY_PLANES,
    SAME_ROOT_SIGMA,
    root_distance2,
    root_for_prior,
)
from wmps_acq.solvers.common import (
    collinear_reason,
    distinct_planes,
    inconsistency,
    pose_on_rows,
    undetermined_pose,
)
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
    points undetermined (condition above ``max_condition``), where the pose fails the
    chi2 gate or its covariance is no determined pose's, and, with few planes, where the
    prior does not pick one of the roots that fit them (`root_for_prior`)."""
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
    p = receivers_obj_mm[tri]
    first = _eq7(sub, receivers_obj_mm, tri, _points(p, prior), max_condition)
    if isinstance(first, Insufficient):
        return first
    if int(distinct_planes(sub)[1].sum()) >= LOW_REDUNDANCY_PLANES:  # one root fits them
        return _published(first, planes, rows, receivers_obj_mm)
    if _same_root(first, prior, first.covariance + prior.covariance):
        # Ended where the body was, within both poses' noise: no other root can be nearer
        # the prior, so the search of every root (4-8 ms a cycle) would pick this one.
        return _published(first, planes, rows, receivers_obj_mm)
    root = root_for_prior(
        sub, receivers_obj_mm, prior, first.R, first.T, max_condition=max_condition
    )
    if isinstance(root, Insufficient):
        return Insufficient(METHOD, f"its root against every root of its rows: {root.reason}")
    if _same_root(first, root, first.covariance):
        return _published(first, planes, rows, receivers_obj_mm)
    # LM from the prior went to another root than the one nearest the prior: Eq. 7 again,
    # started from that root's points (the method unchanged, its initial value the root's).
    again = _eq7(sub, receivers_obj_mm, tri, _points(p, root), max_condition)
    if isinstance(again, Insufficient):
        return again
    if not _same_root(again, root, again.covariance):
        return Insufficient(
            METHOD, "Eqs. 6-7 end at another root than the one nearest the previous pose, "
            "also when started from that root",
        )
    return _published(again, planes, rows, receivers_obj_mm)


def _points(p: FloatArray, pose: PoseSolution) -> FloatArray:
    """The three receivers' global coordinates at ``pose``: Eq. 7's nine unknowns."""
    out: FloatArray = (p @ pose.R_obj2glob.T + pose.T_obj2glob_mm).ravel()
    return out


@dataclass(frozen=True)
class _Eq7:
    """Eqs. 6-7 solved from one start, then Horn: the pose, its response to the rows of
    the three receivers, and its covariance."""

    R: FloatArray
    T: FloatArray
    sensitivity: FloatArray
    covariance: FloatArray


def _eq7(
    sub: PlaneSet, receivers_obj_mm: FloatArray, tri: list[int], x0: FloatArray,
    max_condition: float,
) -> _Eq7 | Insufficient:
    """LM on Eq. 7 from the nine coordinates ``x0``, then Horn; refused where Eq. 7 leaves
    the points undetermined (relative: its conditioning; absolute: a covariance that is no
    determined pose's, `undetermined_pose`), and where the pose fails the chi2 gate on the
    rows used (a false minimum fits them worse than the noise allows, whatever the
    method's own sensitivity says)."""
    p = receivers_obj_mm[tri]
    slot = np.searchsorted(np.array(tri), sub.receiver)  # which of the 3 points each row is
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
    refused = undetermined_pose(METHOD, cov, R, p) or inconsistency(
        METHOD, sub, receivers_obj_mm, R, T
    )
    if refused is not None:
        return refused
    return _Eq7(R, T, sensitivity, cov)


def _same_root(fit: _Eq7, pose: PoseSolution, covariance: FloatArray) -> bool:
    """Whether the three-point pose and ``pose`` (a root of all_planes, or the previous
    pose) are one answer: within `SAME_ROOT_SIGMA` (Mahalanobis) in ``covariance`` (the
    three-point pose's where both estimate the same pose from the same rows, the sum of
    both where they are independent): `all_planes.root_distance2`, the measure its own
    roots are told apart by."""
    try:
        d2 = root_distance2(
            fit.R[None], fit.T[None], pose.R_obj2glob, pose.T_obj2glob_mm, covariance
        )
    except np.linalg.LinAlgError:
        return False
    return bool(d2[0] <= SAME_ROOT_SIGMA**2)


def _published(
    fit: _Eq7, planes: PlaneSet, rows: IntArray, receivers_obj_mm: FloatArray
) -> PoseSolution:
    return pose_on_rows(
        METHOD, fit.R, fit.T, fit.sensitivity, fit.covariance, planes, rows, receivers_obj_mm
    )
