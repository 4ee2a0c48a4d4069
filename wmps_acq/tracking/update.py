"""Crossings of a moving body: residuals, Jacobian, gating and the Gauss-Newton update.

Each plane crossing k happened at its own time ``t_k``; with the state at ``t``
(see `state`) the receiver was at ``q_k = Exp(phi(tau_k)) R (p_k - c) + x + s(tau_k)``,
``tau_k = t_k - t``. The residual
``n_k . q_k + d_k`` (mm) and its a-priori sigma ``sigma_theta |t_k . (q_k - o_k)|``
are the static solvers' own (`solvers.model.residuals`, `sigma_mm`): a static
body is the special case of zero derivatives.

Jacobian rows (error state order of `state`), with ``g = arm x n`` and
``arm = Exp(phi) R (p - c)``: ``dtheta: Exp(phi)^T g``, ``dx: n``, and for
derivative level k ``tau^(k+1) / (k+1)!`` times ``[J_l(phi)^T g, n]`` (J_l to
first order in phi, which is < 0.05 rad over one cycle).

`solve` is an iterated (Gauss-Newton) Kalman update in information form: it
minimises ``sum (r_k / sigma_k)^2 + e^T L e``, ``e`` the error of the iterate
from a prior state and ``L`` any prior information (the full inverse covariance
for the filter update; only its motion block for a pose from one cycle's
crossings). Sigma is re-evaluated at each iterate and not differentiated, like
the static hot path (`solvers.lm`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from functools import cached_property

import numpy as np
from numpy.typing import NDArray

from wmps_acq.geometry import FloatArray, PlaneSet
from wmps_acq.revolution_noise import RevolutionJitter, RowWeights, row_noise
from wmps_acq.solvers.model import linearity_factor as pose_linearity_factor
from wmps_acq.tracking._motion_kernel import linearise_into
from wmps_acq.tracking.state import MotionState

#: An update step that moves every receiver by less than this (mm) ends the iteration: the
#: next would be ~1e-3 of it (Gauss-Newton near a nearly linear optimum), far below noise.
STEP_TOL_MM = 1e-4
MAX_ITERATIONS = 10
#: A step that moves every receiver by less than this (mm) is the last, taken without
#: re-linearising (residuals updated to first order): the model is linear in position and
#: the rotation's curvature over such a step (~1e-3 rad) is ~1e-4 mm, 0.3 % of a sigma.
LINEAR_STEP_MM = 0.2


@dataclass(frozen=True)
class Linearised:
    """Model of the rows at one state: moved points, residuals, sigmas, Jacobian."""

    q: FloatArray  # (N, 3) global receiver positions at the crossing times
    r: FloatArray  # (N,) residuals, mm (after a final linear step: updated to first order)
    s: FloatArray  # (N,) a-priori (marginal) sigma, mm
    lever: FloatArray  # (N,) t . (q - o), negative on the fan side
    J: FloatArray  # (N, 18) d r / d error state
    #: The rows' revolutions where they share a revolution's noise (None: independent rows).
    jitter: RevolutionJitter | None = None

    @cached_property
    def weights(self) -> RowWeights:
        """How the rows are weighed: whitened where they share a revolution's noise."""
        return self.weights_of(None)

    def weights_of(self, rows: NDArray[np.bool_] | None) -> RowWeights:
        """The weighting of some rows alone (None: all; a revolution loses the rows left out)."""
        if rows is None:
            return row_noise(self.jitter, self.lever, self.s)
        jitter = None if self.jitter is None else self.jitter.select(rows)
        return row_noise(jitter, self.lever[rows], self.s[rows])

    @property
    def weighted(self) -> FloatArray:
        """Residuals in units of their sigma (whitened where rows share noise)."""
        return self.weights.residuals(self.r)

    @cached_property
    def jw(self) -> FloatArray:
        """Jacobian in units of the sigmas (whitened where rows share noise), computed once
        per model."""
        return self.weights.jacobian(self.J)

    @cached_property
    def gradient(self) -> FloatArray:
        """``Jw^T rw``: the crossings' half gradient of their cost."""
        out: FloatArray = self.jw.T @ self.weighted
        return out

    @cached_property
    def info(self) -> FloatArray:
        """``Jw^T Jw``: the crossings' information (the prior's not included)."""
        out: FloatArray = self.jw.T @ self.jw
        return out


def linearise(state: MotionState, planes: PlaneSet, p_centred: FloatArray) -> Linearised:
    """The rows of ``planes`` at ``state``; ``p_centred`` (N, 3) is each row's ``p - c``
    (compiled, `_motion_kernel.linearise_into`: ~20 numpy calls per cycle otherwise)."""
    n = len(planes)
    q, J = np.empty((n, 3)), np.empty((n, state.cov.shape[0]))
    r, s, lev = np.empty((3, n))
    linearise_into(
        planes.time_s, state.t_s, state.deriv, state.R, state.x_mm, p_centred, planes.normals,
        planes.offsets, planes.tangents, planes.pivots, planes.sigma_theta_rad, q, r, s, lev, J,
    )  # fmt: skip
    return Linearised(q, r, s, lev, J, planes.jitter)


def innovation_chi2(lin: Linearised, cov: FloatArray) -> FloatArray:
    """Per row: squared residual over its predicted variance ``J P J^T + sigma^2``."""
    var = ((lin.J @ cov) * lin.J).sum(axis=1) + lin.s**2
    out: FloatArray = lin.r**2 / var
    return out


def innovation_nis(lin: Linearised, prior: MotionState, rows: NDArray[np.bool_]) -> float:
    """Joint chi-square of some rows against the prediction, ``r^T (J P J^T + S)^-1 r``.

    The rows share the prediction's error, so their per-row values are correlated
    and their sum is no chi-square; this is (n dof). By the matrix inversion lemma
    it needs only state-sized solves: ``rw.rw - b^T (P^-1 + Jw^T Jw)^-1 b``,
    ``b = Jw^T rw``.
    """
    try:
        if rows.all():  # then (P^-1 + Jw^T Jw)^-1 b is minus the update's first step
            step = _prior_step(lin, prior.information)
            if step is None:
                return float("inf")
            rw = lin.weighted
            return float(rw @ rw + lin.gradient @ step[0])
        weights = lin.weights_of(rows)
        Jw, rw = weights.jacobian(lin.J[rows]), weights.residuals(lin.r[rows])
        b = Jw.T @ rw
        return float(rw @ rw - b @ np.linalg.solve(prior.information + Jw.T @ Jw, b))
    except np.linalg.LinAlgError:
        return float("inf")


@dataclass(frozen=True)
class Estimate:
    """Result of `solve`: the state with its posterior covariance, and the fit."""

    state: MotionState
    lin: Linearised  # at the solution
    chi2: float  # sum of squared weighted residuals
    iterations: int


def solve(
    planes: PlaneSet,
    p_centred: FloatArray,
    start: MotionState,
    prior: MotionState,
    prior_info: FloatArray,
    *,
    radius_mm: float,
    lin: Linearised | None = None,
    max_iter: int = MAX_ITERATIONS,
) -> Estimate | None:
    """Gauss-Newton from ``start`` (``lin``: the rows already linearised there, if known).

    None when the normal matrix is singular. ``radius_mm`` turns a rotation step
    into mm for the convergence test.
    """
    x = start
    lin = linearise(x, planes, p_centred) if lin is None else lin
    cost = _cost(lin, x, prior, prior_info)
    it = 0
    H: FloatArray | None = None  # the normal matrix of the last step, while lin is unchanged
    for it in range(1, max_iter + 1):  # noqa: B007 (the count is reported)
        step = _step(lin, x, prior, prior_info)
        if step is None:
            return None
        delta, H = step
        if _receiver_step_mm(delta, radius_mm) < LINEAR_STEP_MM:
            # J and s stay those of lin: so does the normal matrix H.
            x, lin = x.boxplus(delta), replace(lin, r=lin.r + lin.J @ delta)
            break
        for _ in range(4):  # step halving: the reweighted cost is nearly quadratic here
            x_new = x.boxplus(delta)
            lin_new = linearise(x_new, planes, p_centred)
            cost_new = _cost(lin_new, x_new, prior, prior_info)
            if cost_new <= cost * (1.0 + 1e-9) + 1e-12:
                break
            delta = 0.5 * delta
        x, lin, cost, H = x_new, lin_new, cost_new, None
        if _receiver_step_mm(delta, radius_mm) < STEP_TOL_MM:
            break
    return _estimate(x, lin, prior_info, it, H)


def _receiver_step_mm(delta: FloatArray, radius_mm: float) -> float:
    w, t = delta[0:3], delta[3:6]
    return math.sqrt(w @ w) * radius_mm + math.sqrt(t @ t)  # = norm(w) r + norm(t)


def _step(
    lin: Linearised, x: MotionState, prior: MotionState, prior_info: FloatArray
) -> tuple[FloatArray, FloatArray] | None:
    """The Gauss-Newton step and the normal matrix it solved."""
    if x is prior:  # the prior's gradient term is zero: the step the gate may have solved
        return _prior_step(lin, prior_info)
    H = lin.info + prior_info
    grad = lin.gradient + prior_info @ x.boxminus(prior)
    try:
        delta = np.asarray(np.linalg.solve(H, -grad), dtype=np.float64)
    except np.linalg.LinAlgError:
        return None
    return (delta, H) if np.all(np.isfinite(delta)) else None


def _prior_step(lin: Linearised, prior_info: FloatArray) -> tuple[FloatArray, FloatArray] | None:
    """`_step` from the prior itself, memoised on ``lin`` for this ``prior_info`` (the
    gate's joint test and the update's first iteration solve the same system)."""
    memo = lin.__dict__.get("_prior_step")
    if memo is not None and memo[0] is prior_info:
        out: tuple[FloatArray, FloatArray] | None = memo[1]
        return out
    H = lin.info + prior_info
    try:
        delta = np.asarray(np.linalg.solve(H, -lin.gradient), dtype=np.float64)
        out = (delta, H) if np.all(np.isfinite(delta)) else None
    except np.linalg.LinAlgError:
        out = None
    lin.__dict__["_prior_step"] = (prior_info, out)  # frozen: set as cached_property does
    return out


def _estimate(
    x: MotionState, lin: Linearised, prior_info: FloatArray, it: int, H: FloatArray | None
) -> Estimate | None:
    """The estimate at ``x``; ``H``: the normal matrix there, if the last step left it valid."""
    try:
        cov = np.linalg.inv(lin.info + prior_info if H is None else H)
    except np.linalg.LinAlgError:
        return None
    if not np.all(np.isfinite(cov)):
        return None
    rw = lin.weighted
    return Estimate(replace(x, cov=0.5 * (cov + cov.T)), lin, float(rw @ rw), it)


def _cost(lin: Linearised, x: MotionState, prior: MotionState, prior_info: FloatArray) -> float:
    rw = lin.weighted
    if x is prior:
        return float(rw @ rw)
    e = x.boxminus(prior)
    return float(rw @ rw + e @ prior_info @ e)


def linearity_factor(
    planes: PlaneSet,
    p_centred: FloatArray,
    est: Estimate,
    prior_info: FloatArray,
    radius_mm: float,
    limit: float,
) -> float:
    """The smallest factor f >= 1 such that f times the update's pose covariance bounds
    the pose covariance the same update would state at every point 1-sigma (of f times
    it) along its principal axes (the cycle's crossings re-linearised there, the prior's
    information unchanged): `solvers.all_planes`' check of a static fit, applied to the
    filter's posterior (`model.linearity_factor`). inf where it exceeds ``limit`` on the
    way, or where the re-linearised information is singular.

    Why: an iterated update states the covariance at its estimate, and where the cycle's
    crossings fix a direction only non-linearly (a near-critical minimal geometry) the
    estimates land where the information is large, so the stated covariance is the
    stiff region's; fed back as the next cycle's prior, that confidence piles up while
    the estimate drifts (6 planes at 3.5 m: 2-3 mm off at a stated 0.35 mm)."""
    st = est.state
    pose = slice(0, 6)
    dim = st.cov.shape[0]

    def covariance_at(d: FloatArray) -> FloatArray | None:
        delta = np.zeros(dim)
        delta[pose] = d
        lin = linearise(st.boxplus(delta), planes, p_centred)
        try:
            cov2 = np.asarray(np.linalg.inv(lin.info + prior_info)[pose, pose], dtype=np.float64)
        except np.linalg.LinAlgError:
            return None
        return cov2

    return pose_linearity_factor(st.cov[pose, pose], radius_mm, covariance_at, limit)
