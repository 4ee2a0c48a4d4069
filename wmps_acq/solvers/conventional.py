"""The conventional method (seed paper Sec. 2): locate receivers, then Horn.

Every receiver crossed by >= 3 independent planes is located on its own
(`locate.locate_point`); with >= 3 non-collinear located receivers the pose is
Horn's weighted absolute orientation, each point weighted by 1/trace of its
covariance. The pose covariance propagates the points' joint covariance through
Horn: points located in one cycle share each revolution's scan-angle error, so
they are correlated where the transmitters' spin jitters (`_joint_covariance`).
"""

from __future__ import annotations

import numpy as np

from wmps_acq.geometry import FloatArray, PlaneSet
from wmps_acq.revolution_noise import angle_error_covariance
from wmps_acq.solvers.common import collinear_reason, pose_on_rows
from wmps_acq.solvers.horn import horn, horn_covariance
from wmps_acq.solvers.locate import angle_sensitivity, locate_receivers
from wmps_acq.solvers.model import MAX_CONDITION
from wmps_acq.solvers.result import Insufficient, PointSolution, PoseSolution

METHOD = "conventional"


def solve_conventional(
    planes: PlaneSet, receivers_obj_mm: FloatArray, *, max_condition: float = MAX_CONDITION
) -> PoseSolution | Insufficient:
    """Pose from the receivers that can be located alone (each seen by >= 3 planes)."""
    located = locate_receivers(planes, max_condition=max_condition)
    used = np.array(sorted(located), dtype=np.int64)
    reason = collinear_reason(receivers_obj_mm, used)
    if reason is not None:
        return Insufficient(
            METHOD, f"{reason} (located {used.size}: each needs >= 3 independent planes, "
            "e.g. two transmitters)",
        )
    sols = [located[int(i)] for i in used]
    x = np.array([s.position_mm for s in sols])
    weights = np.array([1.0 / np.trace(s.covariance_mm2) for s in sols])
    p = receivers_obj_mm[used]
    R, T = horn(p, x, weights)
    cov = horn_covariance(R, T, p, weights, _joint_covariance(sols, planes))
    rows = np.flatnonzero(np.isin(planes.receiver, used))
    return pose_on_rows(METHOD, R, T, cov, planes, rows, receivers_obj_mm)


def _joint_covariance(sols: list[PointSolution], planes: PlaneSet) -> FloatArray:
    """(3M, 3M) covariance of the stacked located points: each point's own block is its
    covariance; two points located from crossings of one revolution share its error, so
    their points are correlated (without shared noise the off-diagonal blocks are 0)."""
    G = np.zeros((3 * len(sols), len(planes)))
    for i, s in enumerate(sols):
        G[3 * i: 3 * i + 3, s.plane_rows] = angle_sensitivity(planes.select(s.plane_rows), s)
    return angle_error_covariance(G, planes.sigma_theta_rad, planes.jitter)
