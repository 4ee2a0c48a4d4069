"""``all_planes``: our estimator, the maximum-likelihood pose from every plane crossing.

Any mix of receivers, transmitters and single fans with >= 6 independent planes
and >= 3 non-collinear receivers. Each residual is weighted by its angular noise
(sigma_theta times |d r / d theta|) and the pose is optimised on SO(3) x R^3
(`lm.refine`, no penalty terms). Every answer carries the 6x6 covariance from
the weighted Jacobian at the a-priori sigma; a pose whose scaled information is
nearly singular (condition > ``max_condition``) is refused, never guessed. Where
that covariance grows across its own 1-sigma region (a near-critical minimal
geometry: `_Problem.linearised`) it is inflated to bound it there, and the pose is
refused when that takes more than `MAX_LINEARITY_FACTOR`.

Weights: sigma is evaluated at the start of each `lm.refine` call and the fit is
repeated from its result when sigma moved by more than ``WEIGHT_DRIFT``.

Initialisation: the previous pose when given (accepted when the fit from it is
consistent with the noise model), else a cold start. A cold start first tries
the located receivers (`locate.locate_receivers` -> Horn -> refine): when at
least 3 non-collinear receivers are located precisely enough that every pose
passing the chi2 gate keeps each of them within ``UNIQUE_REACH`` of the body's
RMS radius from its located point, the fit has one minimum there (the model is
linear in the receiver positions and the rigid motion is nearly flat over such
a small region), so no other start can find a distinct root and the fit is
accepted if it passes the gate. Otherwise (too few or too imprecise located
receivers, or a fit beyond the gate) the multi-start from `seeds.seed_poses`
(located points, Eq. 9, per-transmitter bearings, a 60-rotation grid) runs:
every start is refined and the end points are compared: the best is returned
only if no other, distinct end point fits the data as well (``chi2`` within
the same gate); otherwise the answer is `Insufficient` ("cannot decide between
roots"), which is what the 6-plane minimal case often is.

Robust mode (``robust=True``): an IRLS fit with a robust loss (``soft_l1`` or
``cauchy``, scale in sigma; `robust.irls`, checked against ``least_squares``)
finds the pose despite outlier crossings, rows beyond ``outlier_sigma`` are
flagged, and the pose is re-estimated from the remaining rows exactly as above
(so its covariance and the root checks are those of clean data). When the
plain fit (from the prior, or the located receivers) already passes the gate
and no crossing is suspect (every leave-one-out residual within
``CLEAN_SIGMA``, a margin below ``outlier_sigma``), IRLS would reject nothing
and re-estimate the same pose from all rows, so that pose is returned at once:
the robust loss costs nothing on clean data.
"""

from __future__ import annotations

from dataclasses import replace
from functools import lru_cache

import numpy as np
from scipy.spatial.transform import Rotation

from wmps_acq.geometry import FloatArray, IntArray, PlaneSet
from wmps_acq.solvers._information_kernel import worst_deleted_z
from wmps_acq.solvers.common import collinear_reason, distinct_planes
from wmps_acq.solvers.horn import horn
from wmps_acq.solvers.lm import Fit, Rows, exp_so3, refine
from wmps_acq.solvers.locate import locate_receivers
from wmps_acq.solvers.model import (
    MAX_CONDITION,
    MIN_REDUNDANCY,
    VARIANCE_ALLOWANCE,
    chi2_gate,
    information,
    linearity_factor,
    nonlinearity_bound,
    redundancy,
    rms_radius,
    unchecked_rows,
)
from wmps_acq.solvers.result import Insufficient, PoseSolution, UncheckedPose, make_pose
from wmps_acq.solvers.robust import irls, robust_cost
from wmps_acq.solvers.seeds import seed_poses, translation_for

METHOD = "all_planes"
#: End points closer than this Mahalanobis distance (in sigma) are one answer, not two.
SAME_ROOT_SIGMA = 5.0
#: Robust mode: loss scale and the outlier flagging threshold, both in units of sigma.
ROBUST_SCALE = 3.0
OUTLIER_SIGMA = 6.0
#: ... and the largest share of a cycle's crossings it may reject: reflections are a few
#: crossings; beyond a quarter the "inliers" are a subset that happens to fit one pose (a
#: moving body's crossings with tracking off, a wrong calibration or clock, two poses'
#: crossings in one cycle), not a pose that outliers disturbed.
MAX_OUTLIER_SHARE = 0.25
#: IRLS only sorts the rows into inliers and outliers here (the pose is re-fitted from the
#: inliers), so it stops once no residual moves by more than this (sigma) per pass: a row
#: within that of the threshold is a coin toss either way. 7-9 passes -> 4-5.
OUTLIER_Z_TOL = 0.01
#: Re-run the fit when the weights (sigma ~ range) moved by more than this fraction from
#: the start: weights 1 % off move the estimate by ~0.01 sigma and cost ~1e-4 efficiency.
WEIGHT_DRIFT = 1e-2
#: Cold start from located receivers: accepted without a multi-start when the gate keeps
#: every located receiver within this fraction of the RMS radius of its located point.
UNIQUE_REACH = 0.05
#: A fit from the prior with fewer distinct planes than this (where other exact roots
#: pass the gate: 6-7 planes, measured) is taken only if no receiver moved from the prior
#: by more than `PRIOR_REACH` of the RMS radius; beyond it the cold start decides.
LOW_REDUNDANCY_PLANES = 12
#: How far (share of the RMS radius) a low-redundancy fit may move every receiver from
#: the prior and still be the root the prior picks. Random poses with 6-8 planes: from a
#: prior 1 deg / 10 mm off none of ~3,000 fits ended at a wrong root; from 3 deg / 30 mm,
#: 15 did, 8-9 deg from the prior (with 6 and 7 planes; none with 8).
PRIOR_REACH = 0.1
#: Beyond that reach, the root nearest the prior is taken when the next nearest moves the
#: body at least this many times as far.
ROOT_MARGIN = 3.0
#: Linearity check (`_Problem.linearity_factor`, ~0.45 ms): run only where the cheap
#: `nonlinearity_bound` allows the variance to change by more than this share across its
#: own 1-sigma region (left uncorrected below: at most 12 % in sigma). The bound overstates
#: the measured change 6-250x: 0.003-0.25 (factors 1.001-1.009) in every seed-setup pattern
#: at the seed and the tracking start pose, 4.8-188 for the refused near-critical ones.
LINEAR_GATE = 0.25
#: The most a covariance may need inflating to bound the covariances across its own
#: 1-sigma region (a 2x larger 1-sigma): the chi2 gate's own tolerance for sigma_theta
#: (`VARIANCE_ALLOWANCE`). Beyond it the first-order covariance is no description of the
#: uncertainty (measured: receivers 1, 3, 5 by one transmitter each at the tracking
#: tests' start pose need 7.6-2e5, every well-determined pattern 1.002) and the pose is
#: refused as not determined.
MAX_LINEARITY_FACTOR = VARIANCE_ALLOWANCE
#: Robust mode skips IRLS when every leave-one-out residual (sigma) is within this: below
#: the outlier threshold by a margin for the shift of the estimate under the robust weights.
CLEAN_MARGIN_SIGMA = 1.5


def solve_all_planes(
    planes: PlaneSet,
    receivers_obj_mm: FloatArray,
    *,
    prior: PoseSolution | None = None,
    robust: bool = False,
    loss: str = "soft_l1",
    robust_scale: float = ROBUST_SCALE,
    outlier_sigma: float = OUTLIER_SIGMA,
    max_condition: float = MAX_CONDITION,
    variance_allowance: float = VARIANCE_ALLOWANCE,
) -> PoseSolution | Insufficient:
    """The ML pose from all rows of ``planes``, or `Insufficient` saying why not.

    Robust mode refuses a pose with a row whose redundancy number is below
    `MIN_REDUNDANCY` (`_unchecked`) as an `UncheckedPose`, which carries the pose for a
    caller that checks it itself (a track's start, which later cycles confirm)."""
    n = len(planes)
    if n < 6:
        return Insufficient(METHOD, f"{n} plane(s): a pose needs at least 6 independent planes")
    used = _distinct_receivers(planes.receiver)
    reason = collinear_reason(receivers_obj_mm, used)
    if reason is not None:
        return Insufficient(METHOD, reason)
    problem = _Problem(planes, receivers_obj_mm, used, max_condition, variance_allowance)
    quick = _from_prior(problem, prior) if prior is not None else _from_located(problem)
    if isinstance(quick, PoseSolution) and (
        not robust
        or (
            problem.worst_deleted_z() <= outlier_sigma - CLEAN_MARGIN_SIGMA
            and _unchecked(problem.planes, problem.redundancy(), quick.plane_rows) is None
        )
    ):
        return problem.linearised(quick)
    if robust:  # (its pose is the inlier fit's, this function's: checked there)
        start = prior if prior is not None or not isinstance(quick, PoseSolution) else quick
        return _robust(problem, start, loss, robust_scale, outlier_sigma, prior)
    if quick is not None:  # the prior's fit passed the gate but leaves the pose undetermined
        return problem.linearised(quick)
    return problem.linearised(_multi_start(problem) if prior is None else _cold_start(problem))


def _distinct_receivers(receiver_rows: IntArray) -> IntArray:
    """``np.unique`` of receiver indices (>= 0, as `check_inputs` ensures) by a count per
    index: receiver indices are small, and this is a third of its cost at ~100 rows."""
    out: IntArray = np.flatnonzero(np.bincount(receiver_rows))
    return out


def _from_prior(problem: _Problem, prior: PoseSolution) -> PoseSolution | Insufficient | None:
    """The fit from the previous pose; None when it is not consistent with the noise model,
    or when it may be another root than the true one (`_beyond_reach`)."""
    fit = problem.refine(prior.R_obj2glob[None], prior.T_obj2glob_mm[None], lambda0=1e-6)
    if fit.weight_drift[0] > WEIGHT_DRIFT:
        fit = problem.refine(fit.R, fit.T, lambda0=1e-6)
    if fit.converged[0] and fit.fan_side_ok[0] and fit.chi2[0] <= problem.gate:
        if _beyond_reach(problem, prior, fit):
            return _nearest_root(problem, prior, fit)
        return problem.finish_fit(fit)
    return None


def root_for_prior(
    planes: PlaneSet,
    receivers_obj_mm: FloatArray,
    prior: PoseSolution,
    R: FloatArray,
    T: FloatArray,
    *,
    max_condition: float = MAX_CONDITION,
) -> PoseSolution | Insufficient:
    """The root of ``planes`` the prior picks, by this estimator's rule (`_nearest_root`):
    every root the multi-start finds, plus the fit from another method's answer (R, T),
    and the one nearest the prior when the next moves the body `ROOT_MARGIN` times as far;
    `Insufficient` ("cannot decide between roots") otherwise.

    For a paper method that takes the previous pose as its start (three_point): where
    few planes leave several exact roots, its minimisation from the prior may end at any
    of them, and only a look at all of them says whether the prior decides.
    """
    used = _distinct_receivers(planes.receiver)
    problem = _Problem(planes, receivers_obj_mm, used, max_condition, VARIANCE_ALLOWANCE)
    near = problem.refine(R[None], T[None], lambda0=1e-6)
    return _nearest_root(problem, prior, near)


def _moved(problem: _Problem, prior: PoseSolution, R: FloatArray, T: FloatArray) -> FloatArray:
    """How far (mm) each pose (R (S, 3, 3), T (S, 3)) puts the receivers used from where
    the prior has them: the largest displacement of one, per pose."""
    dR = (R - prior.R_obj2glob).transpose(0, 2, 1)
    d = problem.used_points @ dR + (T - prior.T_obj2glob_mm)[:, None]
    out: FloatArray = np.sqrt(np.max(np.einsum("smi,smi->sm", d, d), axis=1))
    return out


def _beyond_reach(problem: _Problem, prior: PoseSolution, fit: Fit) -> bool:
    """Whether a fit from the prior that passed the gate may be the wrong root.

    With few planes several exact roots pass the gate, and LM from a prior the body has
    moved away from (a jump while it was hidden, a stale prior) can end at any of them,
    also past the true one: 8-9 deg off at a stated 0.2 deg. So a low-redundancy fit
    that moved some receiver by more than `PRIOR_REACH` of the body's radius is checked
    against every root (`_nearest_root`).
    """
    if _moved(problem, prior, fit.R, fit.T)[0] <= PRIOR_REACH * problem.radius:
        return False
    return int(distinct_planes(problem.planes)[1].sum()) < LOW_REDUNDANCY_PLANES


def _nearest_root(problem: _Problem, prior: PoseSolution, near: Fit) -> PoseSolution | Insufficient:
    """The root nearest the prior, when it is clearly the nearest.

    Every root the multi-start finds (and the fit from the prior) that passes the gate is
    a candidate; the prior picks the one that moves the body least from it, provided the
    next one moves it `ROOT_MARGIN` times as far: the body more likely moved little than
    much. Otherwise the prior does not decide, and neither do the data.
    """
    R0, T0 = seed_poses(problem.planes, problem.receivers)
    ends = _end_points(problem, np.concatenate([near.R, R0]), np.concatenate([near.T, T0]))
    if isinstance(ends, Insufficient):
        return ends
    fit, ok = ends
    ok = ok[fit.chi2[ok] <= problem.gate]
    if ok.size == 0:  # (the fit from the prior passed it: re-weighting moved it out)
        return problem.finish_fit(near)
    moved = _moved(problem, prior, fit.R[ok], fit.T[ok])
    ok = ok[np.argsort(moved)]
    best = problem.finish(fit.R[ok[0]], fit.T[ok[0]], fit.iterations)
    if isinstance(best, Insufficient):
        return best
    roots = _distinct_roots(fit, [int(k) for k in ok], best)
    if len(roots) > 1:
        first, second = _moved(problem, prior, fit.R[roots[:2]], fit.T[roots[:2]])
        if second < ROOT_MARGIN * first:
            return Insufficient(
                METHOD,
                f"cannot decide between roots: the {len(problem.planes)} planes fit "
                f"{len(roots)} poses, and the previous pose is {first:.3g} mm from one and "
                f"{second:.3g} mm from another",
            )
    return best


class _Problem:
    """One pose problem: the rows, their receivers' object coordinates and the gates."""

    def __init__(
        self,
        planes: PlaneSet,
        receivers_obj_mm: FloatArray,
        used: IntArray,
        max_condition: float,
        variance_allowance: float,
    ) -> None:
        self.planes = planes
        self.receivers = receivers_obj_mm
        self.p_rows = receivers_obj_mm[planes.receiver]
        self.rows = Rows(planes, self.p_rows)
        self.receivers_used = tuple(used.tolist())
        #: (M, 3) the object-frame positions of the receivers used.
        self.used_points = receivers_obj_mm[used]
        self.radius = _radius(np.ascontiguousarray(self.used_points).tobytes())
        self.dof = len(planes) - 6
        self.gate = chi2_gate(self.dof) * (variance_allowance if self.dof > 0 else 1.0)
        self.max_condition = max_condition
        self.variance_allowance = variance_allowance
        #: Of the last `finish` that gave a pose: (Jw, z, covariance_centred) there (weighted, or
        #: whitened where rows share noise).
        self._finished: tuple[FloatArray, FloatArray, FloatArray] | None = None
        #: Of the last `finish` that gave a pose: (R, centroid, covariance_centred,
        #: condition), what `linearised` starts from (the answer is always that pose).
        self._linear_inputs: tuple[FloatArray, FloatArray, FloatArray, float] | None = None

    def refine(self, R0: FloatArray, T0: FloatArray, *, lambda0: float) -> Fit:
        return refine(self.rows, R0, T0, radius_mm=self.radius, lambda0=lambda0)

    def finish(
        self,
        R: FloatArray,
        T: FloatArray,
        iterations: int,
        fit: Fit | None = None,
    ) -> PoseSolution | Insufficient:
        """The PoseSolution at (R, T), or Insufficient when the pose is underdetermined.

        ``fit``: the one-start fit that ended at (R, T), whose model and weighted system
        there are reused (see `finish_fit`).
        """
        if fit is not None and fit.end_system is not None:
            Jw, c, z = fit.end_system
            r, lever = fit.r[0], fit.lever[0]
        else:
            evaluated = self.rows.evaluate(R[None], T[None]) if fit is None else (
                fit.q, fit.r, fit.lever
            )
            Jw, c, r, z = self.rows.weighted_jacobian(R, T, evaluated)
            lever = evaluated[2][0]
        info = information(Jw, c - T, self.radius)
        if not info.condition <= self.max_condition:
            return Insufficient(
                METHOD,
                f"underdetermined: the {len(self.planes)} planes leave a pose direction "
                f"nearly free (condition {info.condition:.3g} > {self.max_condition:.3g})",
            )
        self._finished = (Jw, z, info.covariance_centred)
        self._linear_inputs = (R, c, info.covariance_centred, info.condition)
        rows = np.arange(len(self.planes))
        return make_pose(
            METHOD, R, T, info.covariance, r, self.receivers_used, rows,
            float(self.planes.time_s.sum()) / len(self.planes), chi2=float((z * z).sum()),
            iterations=iterations, residual_sigma_mm=self.rows.sigma(lever),
        )

    def linearised(self, sol: PoseSolution | Insufficient) -> PoseSolution | Insufficient:
        """The answer ``sol`` (the pose `finish` gave last, for all rows) with its covariance
        checked over its own 1-sigma region: unchanged where the cheap bound allows no
        change worth correcting (`LINEAR_GATE`), inflated by `linearity_factor` where the
        covariance grows across it, refused where that needs more than
        `MAX_LINEARITY_FACTOR`. Applied once, to the answer chosen: the root comparisons
        before it use the covariances at the roots, as they always did."""
        if not isinstance(sol, PoseSolution):
            return sol
        R, T = sol.R_obj2glob, sol.T_obj2glob_mm
        last = self._linear_inputs
        # every answer is the pose `finish` gave last (its roots compared, nothing after)
        assert last is not None
        assert last[0] is R
        _, c, cov_centred, cond = last
        if not nonlinearity_bound(cov_centred, cond, self.radius) > LINEAR_GATE:
            return sol
        factor = self.linearity_factor(R, T, c, cov_centred)
        if not factor <= MAX_LINEARITY_FACTOR:
            return Insufficient(
                METHOD,
                f"not determined to first order: across its own 1-sigma region the "
                f"covariance of the {len(self.planes)} planes grows by a factor "
                f"{factor:.3g} (> {MAX_LINEARITY_FACTOR:g}), so no covariance at the "
                "estimate describes the pose's uncertainty (a near-critical geometry)",
            )
        cov = sol.covariance * factor
        std = np.sqrt(np.maximum(cov.diagonal(), 0.0))
        return replace(
            sol, covariance=cov, std_position_mm=std[3:], std_rotation_deg=np.degrees(std[:3])
        )

    def linearity_factor(
        self, R: FloatArray, T: FloatArray, c: FloatArray, cov_centred: FloatArray
    ) -> float:
        """`model.linearity_factor` of the covariance at (R, T), the planes re-linearised at
        each point of its 1-sigma region; inf (refused) beyond `MAX_LINEARITY_FACTOR`."""

        def covariance_at(d: FloatArray) -> FloatArray:
            E = exp_so3(d[None, :3])[0]
            R2, T2 = E @ R, E @ (T - c) + c + d[3:]
            Jw, c2, _, _ = self.rows.weighted_jacobian(R2, T2)
            cov2: FloatArray = information(Jw, c2 - T2, self.radius).covariance_centred
            return cov2

        return linearity_factor(cov_centred, self.radius, covariance_at, MAX_LINEARITY_FACTOR)

    def finish_fit(self, fit: Fit) -> PoseSolution | Insufficient:
        """`finish` at the end point of a one-start fit, reusing what it computed there."""
        return self.finish(fit.R[0], fit.T[0], fit.iterations, fit)

    def redundancy(self) -> FloatArray:
        """Each row's redundancy number (`model.redundancy`) at the last pose `finish` gave
        (zeros before one: nothing is checked)."""
        if self._finished is None:
            return np.zeros(len(self.planes))
        Jw, _, cov = self._finished
        return redundancy(Jw, cov, self.planes.jitter)

    def worst_deleted_z(self) -> float:
        """The largest leave-one-out residual ``|z_i| / (1 - h_i)`` (sigma), h the leverages
        of the weighted Jacobian, at the last pose `finish` gave (inf before one, and when a
        row alone fixes a direction, h = 1); computed on demand: only robust mode asks.

        For a linear model this is row i's residual from the fit without row i: what a
        robust fit that discounts that row would leave it at (compiled:
        `_information_kernel.worst_deleted_z`)."""
        return float("inf") if self._finished is None else worst_deleted_z(*self._finished)


@lru_cache(maxsize=1024)
def _radius(points_bytes: bytes) -> float:
    """RMS radius (mm, at least 1) of a receiver layout, cached: layouts recur every cycle."""
    return max(rms_radius(np.frombuffer(points_bytes, dtype=np.float64).reshape(-1, 3)), 1.0)


def _cold_start(problem: _Problem) -> PoseSolution | Insufficient:
    located = _from_located(problem)
    return located if located is not None else _multi_start(problem)


def _from_located(problem: _Problem) -> PoseSolution | None:
    """The fit from the located receivers when it is the only root the gate allows, else None.

    Every pose with chi2 <= gate keeps each located receiver j within
    ``sqrt(gate * lambda_max(C_j))`` of its located point (the chi2 of j's rows is
    its minimum plus the Mahalanobis distance of its position), so when that reach
    is small against the body the gate's region holds one minimum: the one found.
    """
    planes, receivers = problem.planes, problem.receivers
    located = locate_receivers(planes)
    used = np.array(sorted(located), dtype=np.int64)
    if collinear_reason(receivers, used) is not None:
        return None
    worst_var = max(float(np.linalg.eigvalsh(located[int(i)].covariance_mm2)[-1]) for i in used)
    if not np.sqrt(problem.gate * worst_var) <= UNIQUE_REACH * problem.radius:
        return None
    x = np.array([located[int(i)].position_mm for i in used])
    R, _ = horn(receivers[used], x, np.ones(used.size))
    R0 = R[None]
    first = problem.refine(R0, translation_for(planes, problem.p_rows, R0), lambda0=1e-3)
    fit = problem.refine(first.R, first.T, lambda0=1e-6)  # weights at the end point
    if not (fit.converged[0] and fit.fan_side_ok[0] and fit.chi2[0] <= problem.gate):
        return None
    best = problem.finish_fit(fit)
    return best if isinstance(best, PoseSolution) else None


def _end_points(
    problem: _Problem, R0: FloatArray, T0: FloatArray
) -> tuple[Fit, IntArray] | Insufficient:
    """Every start refined (twice: seeds far from the answer had their weights wrong too),
    and the end points that converged in front of the fans."""
    first = problem.refine(R0, T0, lambda0=1e-3)
    ok = np.flatnonzero(first.converged & first.fan_side_ok & np.isfinite(first.chi2))
    if ok.size == 0:
        return Insufficient(
            METHOD, f"no start of {len(R0)} converged to a pose in front of the fans"
        )
    fit = problem.refine(first.R[ok], first.T[ok], lambda0=1e-6)
    ok = np.flatnonzero(fit.converged & fit.fan_side_ok & np.isfinite(fit.chi2))
    if ok.size == 0:
        return Insufficient(METHOD, "no start converged after re-weighting")
    return fit, ok


def _multi_start(problem: _Problem) -> PoseSolution | Insufficient:
    ends = _end_points(problem, *seed_poses(problem.planes, problem.receivers))
    if isinstance(ends, Insufficient):
        return ends
    fit, ok = ends
    ok = ok[np.argsort(fit.chi2[ok])]
    best = problem.finish(fit.R[ok[0]], fit.T[ok[0]], fit.iterations)
    if isinstance(best, Insufficient):
        return best
    if fit.chi2[ok[0]] > problem.gate:
        return Insufficient(
            METHOD,
            f"residuals inconsistent with the noise model (chi2 {fit.chi2[ok[0]]:.3g} for "
            f"{problem.dof} dof): an outlier crossing? (robust=True rejects outliers)",
        )
    roots = _distinct_roots(fit, [int(k) for k in ok if fit.chi2[k] <= problem.gate], best)
    if len(roots) > 1:
        return Insufficient(
            METHOD,
            f"cannot decide between roots: {len(roots)} distinct poses fit the "
            f"{len(problem.planes)} planes equally well (a previous pose would pick one)",
        )
    return best


def _distinct_roots(fit: Fit, plausible: list[int], best: PoseSolution) -> list[int]:
    """One end point per distinct root (Mahalanobis distance > SAME_ROOT_SIGMA apart)."""
    roots: list[int] = []
    rest = np.array(plausible, dtype=np.int64)
    while rest.size:
        k = int(rest[0])
        roots.append(k)
        d2 = root_distance2(fit.R[rest], fit.T[rest], fit.R[k], fit.T[k], best.covariance)
        rest = rest[d2 > SAME_ROOT_SIGMA**2]
    return roots


def root_distance2(
    R: FloatArray, T: FloatArray, R0: FloatArray, T0: FloatArray, covariance: FloatArray
) -> FloatArray:
    """The squared Mahalanobis distance of each pose (R (S, 3, 3), T (S, 3)) from (R0, T0)
    in ``covariance`` (contract order: the rotation vector of ``R R0^T``, then ``T - T0``):
    within `SAME_ROOT_SIGMA` two poses are one answer (distinct roots lie degrees apart).
    Raises `numpy.linalg.LinAlgError` where ``covariance`` is singular."""
    w = Rotation.from_matrix(R @ R0.T).as_rotvec()
    delta = np.hstack([w, T - T0])
    out: FloatArray = np.einsum("si,is->s", delta, np.linalg.solve(covariance, delta.T))
    return out


def _robust(
    problem: _Problem,
    start: PoseSolution | None,
    loss: str,
    robust_scale: float,
    outlier_sigma: float,
    prior: PoseSolution | None,
) -> PoseSolution | Insufficient:
    """IRLS from ``start`` (the prior, or a cold start's fit that passed the gate but left a
    suspect row: a pose in the right basin either way), else from the best of the seeds;
    then the plain fit of the inliers (from ``prior``, if any)."""
    planes = problem.planes
    if start is not None:
        R0, T0 = start.R_obj2glob, start.T_obj2glob_mm
    else:
        Rs, Ts = seed_poses(planes, problem.receivers)
        fit = problem.refine(Rs, Ts, lambda0=1e-3)
        _, r, lev = problem.rows.evaluate(fit.R, fit.T)
        cost = robust_cost(r / problem.rows.sigma(lev), loss, robust_scale)
        cost[~(fit.fan_side_ok & np.isfinite(cost))] = np.inf
        k = int(np.argmin(cost))
        R0, T0 = fit.R[k], fit.T[k]
    _, _, z = irls(
        problem.rows, R0, T0, radius_mm=problem.radius, loss=loss, scale=robust_scale,
        z_tol=OUTLIER_Z_TOL,
    )  # fmt: skip
    inliers = np.flatnonzero(np.abs(z) <= outlier_sigma)
    sol = _inlier_fit(problem, inliers, prior)
    if isinstance(sol, PoseSolution):
        # The robust loss bounds the outliers' pull, it does not end it: re-sorted at the
        # clean fit, rows it pulled past the threshold come back (once; none leaves).
        _, r, lev = problem.rows.evaluate(sol.R_obj2glob[None], sol.T_obj2glob_mm[None])
        again = np.flatnonzero(np.abs(r[0] / problem.rows.sigma(lev)[0]) <= outlier_sigma)
        if np.setdiff1d(again, inliers).size:
            inliers = np.union1d(inliers, again)
            sol = _inlier_fit(problem, inliers, prior)
    outliers = np.setdiff1d(np.arange(len(planes)), inliers)
    if outliers.size > MAX_OUTLIER_SHARE * len(planes):
        return Insufficient(
            METHOD,
            f"the robust fit rejects {outliers.size} of {len(planes)} crossings, more than "
            "reflections explain: they disagree with any one pose (a moving body untracked, "
            "a wrong calibration?)",
        )
    if isinstance(sol, Insufficient):
        return Insufficient(METHOD, f"after rejecting {outliers.size} outlier(s): {sol.reason}")
    sol = replace(sol, plane_rows=inliers[sol.plane_rows], outliers=outliers)
    unchecked = _unchecked(planes, _redundancy_at(problem, sol), sol.plane_rows)
    return sol if unchecked is None else UncheckedPose(METHOD, unchecked, sol)


def _redundancy_at(problem: _Problem, sol: PoseSolution) -> FloatArray:
    """The redundancy numbers of the rows ``sol`` used (``sol.plane_rows`` of the problem's)
    at its pose, weighted as its fit was."""
    sub = problem.planes.select(sol.plane_rows)
    rows = Rows(sub, problem.receivers[sub.receiver])
    Jw, c, _, _ = rows.weighted_jacobian(sol.R_obj2glob, sol.T_obj2glob_mm)
    info = information(Jw, c - sol.T_obj2glob_mm, problem.radius)
    out = np.zeros(len(problem.planes))
    out[sol.plane_rows] = redundancy(Jw, info.covariance_centred, sub.jitter)
    return out


def _unchecked(planes: PlaneSet, r: FloatArray, used: IntArray) -> str | None:
    """Why robust mode cannot stand by a pose from the rows ``used`` of ``planes`` (its
    `UncheckedPose` reason): one has
    a redundancy number (``r``, per row of ``planes``) below `MIN_REDUNDANCY` (`model`'s
    derivation), so a
    reflection on it would pass every test (the fit absorbs it) and move the pose by up
    to ``sqrt((1 - r) / r)`` times its minimal detectable bias in its own sigma; or None.

    Robust mode promises that a reflection is rejected, not published: where a row
    escapes every test that promise cannot be kept, and the pose is refused. Without
    robust mode (and for the paper's methods, which have none) such poses are solved as
    they always were."""
    found = unchecked_rows(r[used], MIN_REDUNDANCY)
    if found is None:
        return None
    weak, note = used[found[0]], found[1]
    names = ", ".join(
        f"{int(i)} (receiver {int(planes.receiver[i])}, transmitter "
        f"{int(planes.transmitter[i])} fan {int(planes.plane[i])})"
        for i in weak[:4]
    ) + (f" and {weak.size - 4} more" if weak.size > 4 else "")
    return (
        f"robust mode cannot check crossing(s) {names} "
        f"({note} into the pose): the "
        f"{used.size} planes kept fix the pose with too little to spare"
    )


def _inlier_fit(
    problem: _Problem, inliers: IntArray, prior: PoseSolution | None
) -> PoseSolution | Insufficient:
    """The plain fit of the rows ``inliers`` (its ``plane_rows`` index them)."""
    return solve_all_planes(
        problem.planes.select(inliers), problem.receivers, prior=prior,
        max_condition=problem.max_condition, variance_allowance=problem.variance_allowance,
    )  # fmt: skip
