"""The conventional method (seed paper Sec. 2): locate receivers, then Horn.

Every receiver crossed by >= 3 independent planes is located on its own
(`locate.locate_point`); with >= 3 non-collinear located receivers the pose is
Horn's weighted absolute orientation, each point weighted by 1/trace of its
covariance. The pose's response to its rows is Horn's to the located points
times theirs to the rows (`sensitivity`): points located in one cycle share each
revolution's scan-angle error (and each transmitter's calibration error), so they
are correlated, and the covariance is taken over all the rows at once.

A pose whose rows fail the chi2 gate is refused: a point located from exactly
three planes fits them whatever their errors, so one bad crossing (a reflection)
or a wrong object model would otherwise be published with the small covariance
of a good pose (0.42 mm / 0.48 deg off at a stated 0.04 mm, for one 0.05 deg
reflection on the seed setup).
"""

from __future__ import annotations

import numpy as np

from wmps_acq.geometry import FloatArray, PlaneSet
from wmps_acq.solvers.common import collinear_reason, inconsistency, pose_on_rows
from wmps_acq.solvers.horn import horn, horn_sensitivity
from wmps_acq.solvers.locate import locate_receivers, offset_sensitivity
from wmps_acq.solvers.model import MAX_CONDITION, lever
from wmps_acq.solvers.result import Insufficient, PointSolution, PoseSolution
from wmps_acq.solvers.sensitivity import angle_covariance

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
    rows = np.flatnonzero(np.isin(planes.receiver, used))
    sub = planes.select(rows)
    refused = inconsistency(METHOD, sub, receivers_obj_mm, R, T)
    if refused is not None:  # each point fits its planes; the body fits not all of them
        return refused
    sensitivity = horn_sensitivity(R, T, p, weights) @ _points_sensitivity(sols, planes)[:, rows]
    located_at = x[np.searchsorted(used, sub.receiver)]
    cov = angle_covariance(sensitivity, sub, lever(sub, located_at))
    return pose_on_rows(METHOD, R, T, sensitivity, cov, planes, rows, receivers_obj_mm)


def _points_sensitivity(sols: list[PointSolution], planes: PlaneSet) -> FloatArray:
    """(3M, N): the stacked located points' response to an offset of each row of
    ``planes``; a point moves with its own rows alone, but two points located from
    crossings of one revolution share its error, so the pose's covariance is taken
    over all the rows together (without shared noise the points are independent)."""
    G = np.zeros((3 * len(sols), len(planes)))
    for i, s in enumerate(sols):
        G[3 * i: 3 * i + 3, s.plane_rows] = offset_sensitivity(planes.select(s.plane_rows), s)
    return G
