"""Point location, the wMPS principle: a receiver lies on every plane that crossed it.

Its global position is the weighted least-squares intersection of those planes
(>= 3 with independent normals, e.g. both planes of one transmitter and one of
another). Each plane is weighted by its angular noise turned into a distance at
the point (`model.sigma_mm`); as that depends on the point, the linear solve is
repeated with the weights at the previous solution (the weights change by
< 1e-3 relative per mm, so two passes reach the fixed point to rounding).

A receiver that moves does not lie on one point: the crossings of one cycle happen
at different instants (up to a revolution apart across transmitters, ~55 ms), so a
probe at 30 mm/s blurs a still fit by up to ~1 mm against a 1-sigma of ~0.05 mm,
and with 4 planes the chi2 test has one degree of freedom and misses most of it.
With a `MotionPrior` (velocity, acceleration, ... at the instant wanted, with their
covariance, from the point's track: `wmps_acq.tracking.point_track`) every crossing
is evaluated at its own time, ``n_k . (x + s(tau_k)) + d_k = 0`` with
``s(tau) = sum_i deriv[i] tau^(i+1) / (i+1)!``: position and motion are fitted
together, the motion held by its prior and the position by this cycle's planes
alone, so the point is still this cycle's, moved to one instant, and its covariance
carries what the motion's uncertainty adds (`fit_with_prior`).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from wmps_acq.geometry import FloatArray, IntArray, PlaneSet
from wmps_acq.revolution_noise import RowWeights, row_noise
from wmps_acq.solvers.model import (
    MAX_CONDITION,
    MIN_REDUNDANCY,
    VARIANCE_ALLOWANCE,
    chi2_gate,
    lever,
    redundancy,
    sigma_mm,
    unchecked_rows,
)
from wmps_acq.solvers.result import Insufficient, PointSolution

METHOD = "locate"
_REWEIGHT_PASSES = 3
#: `fit_with_prior` starts from the planes' intersection with the receiver moved by the
#: prior's motion (sub-mm from the weighted answer): one reweighting reaches the fixed
#: point to ~1e-6 of a sigma, the second confirms it.
_PRIOR_PASSES = 2
#: Leave-one-out fits closer than this Mahalanobis distance (sigma) are one answer.
SAME_POINT_SIGMA = 5.0


@dataclass(frozen=True)
class MotionPrior:
    """What is known of a point's motion at ``t_s``, the instant its position is wanted.

    ``deriv`` (K, 3): velocity, acceleration, ... (mm/s^k, global axes); ``cov``
    (3K, 3K): their covariance, level-major (velocity x, y, z, acceleration x, ...).
    """

    t_s: float
    deriv: FloatArray
    cov: FloatArray

    @property
    def order(self) -> int:
        return int(self.deriv.shape[0])

    def information(self) -> tuple[FloatArray, FloatArray]:
        """The prior as `fit_with_prior` takes it: mean of the state ``[x, deriv...]``
        (x unused) and its information, zero on the position (the planes fix it)."""
        k = self.order
        mean = np.concatenate([np.zeros(3), self.deriv.ravel()])
        info = np.zeros((3 * (k + 1), 3 * (k + 1)))
        info[3:, 3:] = scaled_inverse(self.cov)
        return mean, info


@dataclass(frozen=True)
class PriorFit:
    """`fit_with_prior`'s answer: the state ``[x, deriv...]`` at ``t_s`` and its covariance,
    the whitened normals (the planes' own conditioning), chi2 (rows and prior terms), and
    each crossing's residual (mm) with its receiver where the state puts it then."""

    z: FloatArray
    cov: FloatArray
    normals_w: FloatArray
    chi2: float
    r: FloatArray


def locate_point(
    planes: PlaneSet,
    *,
    max_condition: float = MAX_CONDITION,
    motion: MotionPrior | None = None,
    min_redundancy: float = MIN_REDUNDANCY,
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

    Every crossing the point keeps must be checked by the others: its redundancy
    number (`model.redundancy`, ``1 - h`` of the weighted leverage) at least
    ``min_redundancy`` (`model.MIN_REDUNDANCY`, 0.1: a reflection of 22 sigma or more
    is then detected with 80 % power). A crossing below it is fitted (nearly) exactly
    whatever its error: 3 planes, or one transmitter's two fans in two revolutions
    plus a single fan of another, whose fan then fixes one direction alone. Such a
    point is `Insufficient` ("no crossing checks ..."): a 0.02 deg reflection on that
    fan put it 2 mm off at a stated 0.07 mm, 1 deg 98 mm. ``min_redundancy=0`` turns
    the test off, for a caller with a check of its own (a pose's starts and the
    conventional method, whose pose faces the chi2 gate of all its rows).

    With ``motion`` the point is located at ``motion.t_s`` with every crossing at its
    own time (module docstring): the same tests, the chi2 then including the motion
    prior's term (still ``n - 3`` degrees of freedom), the covariance the position's
    marginal (the motion's uncertainty included) and ``t_s`` the prior's instant; the
    redundancy test is the caller's there: a motion prior comes from a point's track,
    which gates each crossing against its own prediction of the position before
    (`tracking.point_track`), a check this cycle's planes cannot give (the prior
    leaves the position to them, so 3 planes still fit exactly).
    """
    n = len(planes)
    if n < 3:
        return Insufficient(METHOD, f"{n} plane(s): a point needs at least 3 independent planes")
    if np.unique(planes.receiver).size != 1:
        return Insufficient(METHOD, "the planes belong to several receivers; locate one at a time")
    if not (np.all(np.isfinite(planes.normals)) and np.all(np.isfinite(planes.offsets))):
        return Insufficient(METHOD, "non-finite plane coefficients")
    fit = _fit(planes, np.arange(n), max_condition, motion)
    while not isinstance(fit, Insufficient) and not fit.consistent:
        if len(fit.planes) <= 4:
            return Insufficient(
                METHOD,
                f"the {len(fit.planes)} planes disagree beyond their noise (chi2 {fit.chi2:.3g}): "
                "a wrong crossing (reflection?) that cannot be isolated",
            )
        candidates = [
            _fit(fit.planes.select(keep), fit.rows[keep], max_condition, motion)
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
    if motion is None and fit.redundancy is not None:
        unchecked = _unchecked(fit, min_redundancy)
        if unchecked is not None:
            return unchecked
    return PointSolution(
        position_mm=fit.x,
        covariance_mm2=fit.covariance,
        std_mm=np.sqrt(np.diag(fit.covariance)),
        n_planes=len(fit.planes),
        rms_residual_mm=fit.rms_mm,
        t_s=float(np.mean(fit.planes.time_s)) if motion is None else motion.t_s,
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
    #: Each plane's redundancy number (`model.redundancy`); None for a moving fit.
    redundancy: FloatArray | None = None

    @property
    def consistent(self) -> bool:
        """chi2 within the gate; with no degree of freedom trivially so: what that leaves
        untested is `_unchecked`'s (the redundancy numbers), not this test's."""
        return self.dof == 0 or self.chi2 <= chi2_gate(self.dof) * VARIANCE_ALLOWANCE


def _unchecked(fit: _PointFit, min_redundancy: float) -> Insufficient | None:
    """Why ``fit`` is no checked point (a plane with redundancy below ``min_redundancy``),
    or None."""
    assert fit.redundancy is not None
    found = unchecked_rows(fit.redundancy, min_redundancy)
    if found is None:
        return None
    weak, note = found
    names = ", ".join(
        f"transmitter {int(t)} fan {int(p)}"
        for t, p in zip(fit.planes.transmitter[weak], fit.planes.plane[weak], strict=True)
    )
    return Insufficient(
        METHOD,
        f"no other crossing checks {names} ({note} into the "
        f"point): its {len(fit.planes)} planes fix that direction with none to spare",
    )


def _agree(fits: list[_PointFit]) -> bool:
    """True when every fit lies within `SAME_POINT_SIGMA` of the first (one answer)."""
    first = fits[0]
    for other in fits[1:]:
        d = other.x - first.x
        if float(d @ np.linalg.solve(first.covariance + other.covariance, d)) > SAME_POINT_SIGMA**2:
            return False
    return True


def _fit(
    planes: PlaneSet, rows: IntArray, max_condition: float, motion: MotionPrior | None = None
) -> _PointFit | Insufficient:
    """The weighted least-squares intersection of ``planes`` (the rows ``rows`` of the
    receiver's) and its chi2 (generalised, with the rows whitened, where a revolution's
    noise is shared: `revolution_noise`); with ``motion``, of the crossings each at its
    own time (`_moving_fit`)."""
    n = len(planes)
    transmitters = np.unique(planes.transmitter)
    if transmitters.size < 2:
        return Insufficient(
            METHOD,
            f"the {n} planes are all of transmitter {int(transmitters[0])}: one transmitter's "
            "planes through a point share a line (its planes 1 and 2 of every revolution "
            "are the same two planes), so a point needs planes of >= 2 transmitters",
        )
    if motion is not None:
        return _moving_fit(planes, rows, max_condition, motion)
    A, b = planes.normals, -planes.offsets
    x = _lstsq(A, b)
    for _ in range(_REWEIGHT_PASSES):
        weighed = _weighing(planes, x)
        if weighed is None:
            return Insufficient(METHOD, "a plane's transmitter lies on the point (zero lever)")
        weights, _ = weighed
        Aw, bw = weights.jacobian(A), weights.residuals(b)
        x = _lstsq(Aw, bw)
    unfixed = _unfixed(Aw, max_condition)
    if unfixed is not None:
        return unfixed
    r = A @ x - b
    rw = Aw @ x - bw
    covariance = np.asarray(np.linalg.inv(Aw.T @ Aw), dtype=np.float64)
    return _PointFit(
        planes=planes,
        rows=rows,
        x=x,
        covariance=covariance,
        chi2=float(rw @ rw),
        dof=n - 3,
        rms_mm=float(np.sqrt(np.mean(r**2))),
        redundancy=redundancy(Aw, covariance, planes.jitter),
    )


def _moving_fit(
    planes: PlaneSet, rows: IntArray, max_condition: float, motion: MotionPrior
) -> _PointFit | Insufficient:
    """`_fit` of a moving point: position and motion at ``motion.t_s`` with the motion's
    prior (`fit_with_prior`); the covariance is the position's marginal, the condition
    test the planes' own (the prior cannot fix a position the planes leave open)."""
    n = len(planes)
    mean, info = motion.information()
    fit = fit_with_prior(planes, motion.t_s, mean, info)
    if fit is None:
        return Insufficient(METHOD, "a plane's transmitter lies on the point (zero lever)")
    unfixed = _unfixed(fit.normals_w, max_condition)
    if unfixed is not None:
        return unfixed
    return _PointFit(
        planes=planes,
        rows=rows,
        x=fit.z[:3].copy(),
        covariance=np.ascontiguousarray(fit.cov[:3, :3]),
        chi2=fit.chi2,
        dof=n - 3,
        rms_mm=float(np.sqrt(np.mean(fit.r**2))),
    )


def _unfixed(normals_w: FloatArray, max_condition: float) -> Insufficient | None:
    """Why the whitened plane normals ``normals_w`` (n, 3) do not fix a point (their
    condition above ``max_condition``: parallel planes, or planes sharing one line), or
    None; the test of a still and of a moving fit alike (a motion prior cannot fix a
    position the planes leave open)."""
    sv = np.linalg.svd(normals_w, compute_uv=False)
    if sv[-1] > sv[0] / max_condition:
        return None
    return Insufficient(
        METHOD,
        f"the {len(normals_w)} planes do not fix a point (they nearly share a line: "
        f"condition {sv[0] / max(sv[-1], 1e-300):.3g})",
    )


def motion_design(planes: PlaneSet, t_s: float, order: int) -> tuple[FloatArray, FloatArray]:
    """``H`` (n, 3 (order + 1)): each crossing's residual ``n_k . q_k + d_k`` is
    ``H_k z + d_k`` for the state ``z = [x, deriv...]`` at ``t_s``; and ``basis``
    (n, order + 1), ``tau_k^i / i!``, which moves ``z`` to each crossing's receiver
    position ``q_k = sum_i basis[k, i] z_i``."""
    tau = planes.time_s - t_s
    basis = np.ones((len(planes), order + 1))
    for i in range(1, order + 1):
        basis[:, i] = basis[:, i - 1] * tau / i
    H: FloatArray = (basis[:, :, None] * planes.normals[:, None, :]).reshape(len(planes), -1)
    return H, basis


def fit_with_prior(
    planes: PlaneSet, t_s: float, mean: FloatArray, info: FloatArray
) -> PriorFit | None:
    """The state ``z = [x, velocity, acceleration, ...]`` of one receiver at ``t_s`` from
    its crossings, each at its own time, and a Gaussian prior (``mean``, information
    ``info``; zero information where nothing is known, e.g. the position of a point
    located from this cycle alone). The model is linear in ``z``; only the rows' sigmas
    depend on where the receiver was, so the solve is repeated with the weights there
    (as the still fit's). None where a plane's transmitter lies on the point.

    Minimises ``|W (H z + d)|^2 + (z - mean)^T info (z - mean)``; the normal matrix is
    solved with its diagonal scaled away (the levels span ~12 orders of magnitude).
    """
    order = mean.size // 3 - 1
    H, basis = motion_design(planes, t_s, order)
    b = -planes.offsets
    # the start: the prior, or where it leaves the position open, the planes' own
    # intersection with the receiver moved by the prior's motion
    z = mean.astype(np.float64, copy=True)
    if not np.any(info[:3, :3]):
        z[:3] = _lstsq(planes.normals, b - H[:, 3:] @ mean[3:])
    for _ in range(_PRIOR_PASSES):
        q = np.einsum("ki,ij->kj", basis, z.reshape(order + 1, 3))
        weighed = _weighing_at(planes, q)
        if weighed is None:
            return None
        weights = weighed[0]
        Hw, bw = weights.jacobian(H), weights.residuals(b)
        normal = Hw.T @ Hw + info
        rhs = Hw.T @ bw + info @ mean
        cov = scaled_inverse(normal)
        z = cov @ rhs
    q = np.einsum("ki,ij->kj", basis, z.reshape(order + 1, 3))
    e = z - mean
    rw = Hw @ z - bw
    return PriorFit(
        z=z,
        cov=cov,
        normals_w=weights.jacobian(planes.normals),
        chi2=float(rw @ rw + e @ info @ e),
        r=np.einsum("ij,ij->i", planes.normals, q) + planes.offsets,
    )


def scaled_inverse(a: FloatArray) -> FloatArray:
    """The inverse of a symmetric positive-definite matrix whose diagonal spans many orders
    of magnitude (state levels in mm/s^k): scaled to a unit diagonal, inverted, unscaled."""
    d = 1.0 / np.sqrt(np.diag(a))
    inv = np.linalg.inv(a * d[:, None] * d[None, :])
    out: FloatArray = 0.5 * (inv + inv.T) * d[:, None] * d[None, :]
    return out


def _weighing(planes: PlaneSet, x: FloatArray) -> tuple[RowWeights, FloatArray] | None:
    """The rows' weighing at the point ``x`` and their levers there; None where a plane's
    transmitter lies on the point (zero lever)."""
    return _weighing_at(planes, x[None, :].repeat(len(planes), 0))


def _weighing_at(planes: PlaneSet, q: FloatArray) -> tuple[RowWeights, FloatArray] | None:
    """`_weighing` with each row's receiver at its own ``q[k]`` (a moving point)."""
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
    (``plane_rows`` index ``planes``); a crossing no other checks is no reason to leave a
    receiver out here (`locate_point`'s ``min_redundancy``): these are a pose's starts
    and the conventional method's points, whose pose faces the chi2 gate of every row."""
    out: dict[int, PointSolution] = {}
    for receiver in np.unique(planes.receiver):
        own = np.flatnonzero(planes.receiver == receiver)
        sol = locate_point(planes.select(own), max_condition=max_condition, min_redundancy=0.0)
        if isinstance(sol, PointSolution):
            out[int(receiver)] = dataclasses.replace(sol, plane_rows=own[sol.plane_rows])
    return out


def _lstsq(A: FloatArray, b: FloatArray) -> FloatArray:
    return np.asarray(np.linalg.lstsq(A, b, rcond=None)[0], dtype=np.float64)
