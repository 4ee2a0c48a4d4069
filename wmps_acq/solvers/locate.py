"""Point location, the wMPS principle: a receiver lies on every plane that crossed it.

Its global position is the weighted least-squares intersection of those planes
(>= 3 with independent normals, e.g. both planes of one transmitter and one of
another). Each plane is weighted by its angular noise turned into a distance at
the point (`model.sigma_mm`); as that depends on the point, the linear solve is
repeated with the weights at the previous solution (the weights change by
< 1e-3 relative per mm, so two passes reach the fixed point to rounding).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from wmps_acq.geometry import FloatArray, IntArray, PlaneSet
from wmps_acq.revolution_noise import RowWeights, row_noise
from wmps_acq.solvers.model import (
    MAX_CONDITION,
    VARIANCE_ALLOWANCE,
    chi2_gate,
    lever,
    sigma_mm,
)
from wmps_acq.solvers.result import Insufficient, PointSolution

METHOD = "locate"
_REWEIGHT_PASSES = 3
#: Leave-one-out fits closer than this Mahalanobis distance (sigma) are one answer.
SAME_POINT_SIGMA = 5.0


def locate_point(
    planes: PlaneSet, *, max_condition: float = MAX_CONDITION
) -> PointSolution | Insufficient:
    """Locate the one receiver crossed by ``planes`` (global frame, mm).

    Returns `Insufficient` for fewer than 3 planes, planes of several receivers,
    non-finite input, planes of one transmitter only (however many revolutions:
    they repeat the same two planes, and their noise alone would pass the
    condition test, placing the point metres off), or planes whose normals do not
    span 3-D (condition number of the weighted design matrix above
    ``max_condition``: parallel planes, or planes sharing one line).

    With redundancy (more than 3 planes) the fit must be consistent with the
    noise model (the chi2 gate of the pose estimator). When it is not, one
    crossing is wrong (a reflection): the plane whose removal leaves the most
    consistent fit is dropped, as long as a check remains (at least 4 planes
    left) and that plane is the only candidate (leave-one-out fits that are
    consistent must agree: with little redundancy, dropping another plane can
    absorb the wrong one). Otherwise the answer is `Insufficient`, never a point
    pulled off by an outlier.
    """
    n = len(planes)
    if n < 3:
        return Insufficient(METHOD, f"{n} plane(s): a point needs at least 3 independent planes")
    if np.unique(planes.receiver).size != 1:
        return Insufficient(METHOD, "the planes belong to several receivers; locate one at a time")
    if not (np.all(np.isfinite(planes.normals)) and np.all(np.isfinite(planes.offsets))):
        return Insufficient(METHOD, "non-finite plane coefficients")
    fit = _fit(planes, np.arange(n), max_condition)
    while not isinstance(fit, Insufficient) and not fit.consistent:
        if len(fit.planes) <= 4:
            return Insufficient(
                METHOD,
                f"the {len(fit.planes)} planes disagree beyond their noise (chi2 {fit.chi2:.3g}): "
                "a wrong crossing (reflection?) that cannot be isolated",
            )
        candidates = [
            _fit(fit.planes.select(keep), fit.rows[keep], max_condition)
            for keep in (np.arange(len(fit.planes)) != k for k in range(len(fit.planes)))
        ]
        fits = [c for c in candidates if not isinstance(c, Insufficient)]
        consistent = [c for c in fits if c.consistent]
        if consistent and not _agree(consistent):
            return Insufficient(
                METHOD,
                "a wrong crossing (reflection?) is detected but several planes could be it: "
                "the remaining planes do not decide which",
            )
        if not fits:
            return Insufficient(METHOD, "no consistent subset of the planes fixes the point")
        fit = min(consistent or fits, key=lambda c: c.chi2 / max(c.dof, 1))
    if isinstance(fit, Insufficient):
        return fit
    return PointSolution(
        position_mm=fit.x,
        covariance_mm2=fit.covariance,
        std_mm=np.sqrt(np.diag(fit.covariance)),
        n_planes=len(fit.planes),
        rms_residual_mm=fit.rms_mm,
        t_s=float(np.mean(fit.planes.time_s)),
        plane_rows=fit.rows,
    )


@dataclass(frozen=True)
class _PointFit:
    planes: PlaneSet
    rows: IntArray
    x: FloatArray
    covariance: FloatArray
    chi2: float
    dof: int
    rms_mm: float

    @property
    def consistent(self) -> bool:
        return self.dof == 0 or self.chi2 <= chi2_gate(self.dof) * VARIANCE_ALLOWANCE


def _agree(fits: list[_PointFit]) -> bool:
    """True when every fit lies within `SAME_POINT_SIGMA` of the first (one answer)."""
    first = fits[0]
    for other in fits[1:]:
        d = other.x - first.x
        if float(d @ np.linalg.solve(first.covariance + other.covariance, d)) > SAME_POINT_SIGMA**2:
            return False
    return True


def _fit(planes: PlaneSet, rows: IntArray, max_condition: float) -> _PointFit | Insufficient:
    """The weighted least-squares intersection of ``planes`` (the rows ``rows`` of the
    receiver's) and its chi2 (generalised, with the rows whitened, where a revolution's
    noise is shared: `revolution_noise`)."""
    n = len(planes)
    transmitters = np.unique(planes.transmitter)
    if transmitters.size < 2:
        return Insufficient(
            METHOD,
            f"the {n} planes are all of transmitter {int(transmitters[0])}: one transmitter's "
            "planes through a point share a line (its planes 1 and 2 of every revolution "
            "are the same two planes), so a point needs planes of >= 2 transmitters",
        )
    A, b = planes.normals, -planes.offsets
    x = _lstsq(A, b)
    for _ in range(_REWEIGHT_PASSES):
        weighed = _weighing(planes, x)
        if weighed is None:
            return Insufficient(METHOD, "a plane's transmitter lies on the point (zero lever)")
        weights, _ = weighed
        Aw, bw = weights.jacobian(A), weights.residuals(b)
        x = _lstsq(Aw, bw)
    sv = np.linalg.svd(Aw, compute_uv=False)
    if not sv[-1] > sv[0] / max_condition:
        return Insufficient(
            METHOD,
            f"the {n} planes do not fix a point (they nearly share a line: "
            f"condition {sv[0] / max(sv[-1], 1e-300):.3g})",
        )
    r = A @ x - b
    rw = Aw @ x - bw
    return _PointFit(
        planes=planes,
        rows=rows,
        x=x,
        covariance=np.asarray(np.linalg.inv(Aw.T @ Aw), dtype=np.float64),
        chi2=float(rw @ rw),
        dof=n - 3,
        rms_mm=float(np.sqrt(np.mean(r**2))),
    )


def _weighing(planes: PlaneSet, x: FloatArray) -> tuple[RowWeights, FloatArray] | None:
    """The rows' weighing at the point ``x`` and their levers there; None where a plane's
    transmitter lies on the point (zero lever)."""
    q = x[None, :].repeat(len(planes), 0)
    s = sigma_mm(planes, q)
    if not np.all(s > 0.0):
        return None
    levers = lever(planes, q)
    return row_noise(planes.jitter, levers, s), levers


def offset_sensitivity(planes: PlaneSet, point: PointSolution) -> FloatArray:
    """``d position_mm / d r`` (3, n) of a located point to an offset of the residual
    ``r = n . x + d`` of each of the ``planes`` it used (``planes.select(point.plane_rows)``
    of its receiver's): a scan-angle error moves a row's ``r`` by its lever times the
    error, a calibration error by its own derivative, so this one response carries
    both into what several located points share (the conventional method); computed
    where that is wanted, not for every located point. ``x = (Aw^T Aw)^-1 Aw^T W b``
    with ``b = -d``.
    """
    weighed = _weighing(planes, point.position_mm)
    if weighed is None:  # not a point `locate_point` returned
        raise ValueError("a plane's transmitter lies on the point (zero lever)")
    weights = weighed[0]
    Aw = weights.jacobian(planes.normals)
    # (Aw^T Aw)^-1 of this same weighing: the point's covariance is the last reweighting
    # pass's, weighed one iterate before its final position
    C = np.linalg.inv(Aw.T @ Aw)
    out: FloatArray = -(C @ Aw.T) @ weights.jacobian(np.eye(len(planes)))
    return out


def locate_receivers(
    planes: PlaneSet, *, max_condition: float = MAX_CONDITION
) -> dict[int, PointSolution]:
    """Every receiver of ``planes`` that can be located on its own, by receiver index
    (``plane_rows`` index ``planes``)."""
    out: dict[int, PointSolution] = {}
    for receiver in np.unique(planes.receiver):
        own = np.flatnonzero(planes.receiver == receiver)
        sol = locate_point(planes.select(own), max_condition=max_condition)
        if isinstance(sol, PointSolution):
            out[int(receiver)] = dataclasses.replace(sol, plane_rows=own[sol.plane_rows])
    return out


def _lstsq(A: FloatArray, b: FloatArray) -> FloatArray:
    return np.asarray(np.linalg.lstsq(A, b, rcond=None)[0], dtype=np.float64)
