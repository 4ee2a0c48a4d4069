"""Checks and bookkeeping shared by the pose methods (pure, no solving)."""

from __future__ import annotations

from functools import lru_cache

import numpy as np

from wmps_acq.geometry import FloatArray, IntArray, PlaneSet
from wmps_acq.so3 import skew
from wmps_acq.solvers._checks_kernel import NOT_FINITE, RECEIVER_OUT_OF_RANGE, rows_defect
from wmps_acq.solvers.model import VARIANCE_ALLOWANCE, chi2_gate, residuals, rms_radius, sigma_mm
from wmps_acq.solvers.result import Insufficient, PoseSolution, make_pose, receivers_of

#: Receivers whose object-frame layout has a second singular value below this fraction
#: of the first (after centring) are treated as collinear: rotation about their line is free.
COLLINEAR_RATIO = 1e-3
#: A pose is determined only while its covariance keeps every receiver it used within this
#: share of the body's RMS radius (1-sigma, worst direction), i.e. a rotation's 3-sigma
#: within about a radian: a first-order covariance describes an uncertainty only where the
#: model is nearly linear over it, and a turn by theta takes a point off the tangent the
#: linear model moves it along by 1 - cos(theta) of its radius, about half its motion at a
#: radian. Published three-point poses of 300 random seed-setup layouts state up to 0.086.
DETERMINED_SHARE = 1.0 / 3.0


def check_inputs(
    method: str, planes: PlaneSet, receivers_obj_mm: FloatArray
) -> Insufficient | None:
    """Refuse input no pose method can use: bad shapes, unknown receivers, non-finite rows.

    The rows are scanned in one compiled pass (`_checks_kernel`; `PlaneSet` holds its
    arrays in the dtypes that reads).
    """
    if receivers_obj_mm.ndim != 2 or receivers_obj_mm.shape[1] != 3:
        return Insufficient(method, f"receivers must be (M, 3), got {receivers_obj_mm.shape}")
    try:
        defect = rows_defect(
            planes.normals, planes.offsets, planes.tangents, planes.pivots,
            planes.sigma_theta_rad, planes.time_s, planes.receiver, len(receivers_obj_mm),
        )  # fmt: skip
    except ValueError as exc:  # wrong dimensions or lengths
        return Insufficient(method, f"malformed plane data: {exc}")
    if defect == RECEIVER_OUT_OF_RANGE:
        return Insufficient(method, "a plane names a receiver outside the object's receiver list")
    if defect == NOT_FINITE:
        return Insufficient(method, "non-finite plane data or sigma <= 0")
    return None


def distinct_planes(planes: PlaneSet) -> tuple[IntArray, IntArray]:
    """The receivers crossed and, for each, its planes counted once per (transmitter, fan):
    a fan seen twice in one cycle (a faster transmitter's second revolution) is nearly the
    same plane again, and adds little beyond the first crossing."""
    identity = np.unique(planes.receiver * 1024 + planes.transmitter * 4 + planes.plane)
    receivers, counts = np.unique(identity // 1024, return_counts=True)
    return receivers, counts


def collinear_reason(receivers_obj_mm: FloatArray, used: IntArray) -> str | None:
    """Why the receivers ``used`` cannot fix a rotation (fewer than 3, or collinear), or None."""
    if used.size < 3:
        return f"{used.size} receiver(s): a pose needs at least 3 non-collinear receivers"
    pts = np.ascontiguousarray(receivers_obj_mm[used], dtype=np.float64)
    return _collinear(pts.tobytes(), tuple(used.tolist()))


@lru_cache(maxsize=1024)
def _collinear(points_bytes: bytes, used: tuple[int, ...]) -> str | None:
    """Cached by layout: the same object and receiver subset recur cycle after cycle."""
    pts = np.frombuffer(points_bytes, dtype=np.float64).reshape(-1, 3)
    sv = np.linalg.svd(pts - pts.mean(0), compute_uv=False)
    if not sv[0] > 0.0:
        return f"receivers {list(used)} are at one point: no rotation is fixed"
    if sv[1] < COLLINEAR_RATIO * sv[0]:
        return f"receivers {list(used)} are collinear: the rotation about their line is free"
    return None


def plane_residuals(
    planes: PlaneSet, receivers_obj_mm: FloatArray, R: FloatArray, T: FloatArray
) -> FloatArray:
    """Point-to-plane residuals (mm) of every row at the pose (R, T)."""
    return residuals(planes, receivers_obj_mm[planes.receiver] @ R.T + T)


def inconsistency(
    method: str, planes: PlaneSet, receivers_obj_mm: FloatArray, R: FloatArray, T: FloatArray
) -> Insufficient | None:
    """The chi2 gate on a paper method's pose, over the rows it used: a wrong minimum or
    a gross crossing fits them worse than the noise model allows, whatever the method's
    own covariance (a first-order sensitivity) says; None when the pose passes."""
    z = plane_residuals(planes, receivers_obj_mm, R, T) / sigma_mm(
        planes, receivers_obj_mm[planes.receiver] @ R.T + T
    )
    dof = len(planes) - 6
    chi2, gate = float(z @ z), chi2_gate(dof) * VARIANCE_ALLOWANCE
    if chi2 <= gate:
        return None
    return Insufficient(
        method,
        f"residuals inconsistent with the noise model (chi2 {chi2:.3g} for {dof} "
        f"degrees of freedom, gate {gate:.3g}): a wrong minimum or a bad crossing",
    )


def undetermined_pose(
    method: str, covariance: FloatArray, R: FloatArray, p_used_obj_mm: FloatArray
) -> Insufficient | None:
    """Why a pose's covariance (contract order) is no determined pose, or None.

    A paper method's conditioning test is relative (its worst direction against its best
    one), so a pose can pass it and still state a 1-sigma of metres and hundreds of
    degrees; this bound is absolute, in the body's own size: each used receiver's 1-sigma
    motion (``dq = w x (R p) + dT``, worst direction) against `DETERMINED_SHARE` of the
    receivers' RMS radius (at least 1 mm).
    """
    q = p_used_obj_mm @ R.T
    J = np.zeros((len(q), 3, 6))
    J[:, :, :3] = -skew(q)  # w x q = -[q]x w
    J[:, :, 3:] = np.eye(3)
    worst = np.linalg.eigvalsh(J @ covariance @ J.transpose(0, 2, 1))[:, -1]
    radius = max(rms_radius(p_used_obj_mm), 1.0)
    k = int(np.argmax(worst))
    sigma = float(np.sqrt(max(worst[k], 0.0)))
    if sigma <= DETERMINED_SHARE * radius:
        return None
    return Insufficient(
        method,
        f"not a determined pose: its covariance lets a receiver move {sigma:.3g} mm "
        f"(1-sigma), more than {DETERMINED_SHARE:.2g} of the body's {radius:.3g} mm RMS radius, "
        "where a first-order covariance no longer describes the uncertainty",
    )


def project_to_so3(M: FloatArray) -> FloatArray | None:
    """The rotation nearest (Frobenius) a 3x3 matrix of any scale; None if it is degenerate.

    Unlike `geometry.nearest_rotation` (a check on printed calibration values) it
    accepts any deviation, and flips the weakest axis when det < 0.
    """
    u, sv, vt = np.linalg.svd(M)
    if not sv[-1] > 1e-9 * sv[0]:
        return None
    R: FloatArray = u @ vt
    if np.linalg.det(R) < 0:
        R = u @ np.diag([1.0, 1.0, -1.0]) @ vt
    return R


def pose_on_rows(
    method: str, R: FloatArray, T: FloatArray, row_sensitivity: FloatArray,
    covariance: FloatArray, planes: PlaneSet, rows: IntArray, receivers_obj_mm: FloatArray,
) -> PoseSolution:
    """A paper method's PoseSolution: residuals, receivers and time of the ``rows`` it used,
    and its response to them (``row_sensitivity``, (6, rows.size))."""
    sub = planes.select(rows)
    return make_pose(
        method, R, T, covariance, plane_residuals(sub, receivers_obj_mm, R, T),
        receivers_of(sub.receiver), rows, float(np.mean(sub.time_s)),
        row_sensitivity=row_sensitivity,
    )
