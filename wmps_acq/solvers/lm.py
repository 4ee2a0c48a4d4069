"""Levenberg–Marquardt on SO(3) x R^3: the hot path of the all-planes estimator.

It refines S starting poses at once (~60 in the cold-start multi-start) with numpy
calls over arrays of shape (S, N, ...); one start (the hot path) runs the same
iteration compiled (`_lm_kernel.pyx`), where numpy's per-call overhead on ~100
rows was most of the cost. The rotation is updated multiplicatively,
``R <- exp([w]x) R``, about the receivers' centroid: there are no penalty terms
and R stays orthonormal.

Weights: each residual is divided by its a-priori sigma evaluated at the START
pose and held fixed, so one call solves a plain weighted least-squares problem
(the same one `reference.reference_fit` hands to scipy.optimize.least_squares,
which the tests compare). Sigma is proportional to the range (~4 m), so it moves
by |dx| / range: the caller re-runs from the result when `Fit.weight_drift` says
the weights moved by more than it tolerates (re-weighting from a fixed point of
sigma, not differentiating it: the derivative of sigma carries no information).

Limits: no robust loss here (see `reference.py`); a start in the wrong basin
converges to a wrong local minimum, which the caller must detect (chi2, fan side).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import NDArray

from wmps_acq.geometry import FloatArray, PlaneSet
from wmps_acq.revolution_noise import RowWeights, apriori_weighing, row_noise
from wmps_acq.solvers._lm_kernel import fit_one, refine_one, weighted_system

#: Convergence: an accepted step that moves every receiver by less than this (mm) ends the
#: iteration. Near the solution each step shrinks the last by a factor ~1e-3 (quadratically
#: on consistent data), so the error left is ~1e-8 mm, far below any noise.
STEP_TOL_MM = 1e-5
#: A step this small (mm) that raises chi2 ends it too: along a descent direction it can
#: raise chi2 only by the rounding of chi2 itself (~1e-11 of it, residuals being
#: differences of ~4 m terms), so the point is the minimum to within it. Retrying with ever
#: more damping found nothing and cost up to a dozen iterations (seen on whitened rows).
ROUNDING_STEP_MM = 1e-7
LAMBDA_MIN, LAMBDA_MAX = 1e-12, 1e12
_MARQUARDT = np.eye(6)
#: `Rows._jacobian_map` (flattened per row, slot 6 j + i) from the normal's components:
#: (a x n)_0 = a_1 n_z - a_2 n_y, (a x n)_1 = a_2 n_x - a_0 n_z, (a x n)_2 = a_0 n_y - a_1 n_x.
_JAC_SLOTS = np.array([6, 12, 13, 1, 2, 8])
_JAC_SOURCES = np.array([2, 1, 0, 2, 1, 0])
_JAC_SIGNS = np.array([1.0, -1.0, 1.0, -1.0, 1.0, -1.0])


def exp_so3(w: NDArray[np.floating[Any]]) -> FloatArray:
    """Rotation matrices ``exp([w]x)`` (S, 3, 3) of rotation vectors w (S, 3), Rodrigues.

    The same matrices as ``Rotation.from_rotvec(w).as_matrix()`` to rounding, without
    its per-call overhead (~15 us for S = 1, one call per LM iteration on the hot path);
    the series of sin(a)/a and (1 - cos a)/a^2 is used for a < 1e-4 rad.
    """
    if w.shape[0] == 1:  # the hot path: scalar arithmetic beats 30 tiny numpy calls
        x, y, z = w[0].tolist()
        a2 = x * x + y * y + z * z
        if a2 < 1e-8:
            A, B = 1.0 - a2 / 6.0, 0.5 - a2 / 24.0
        else:
            a = math.sqrt(a2)
            A, B = math.sin(a) / a, (1.0 - math.cos(a)) / a2
        return np.array([[
            [1.0 - B * (y * y + z * z), B * x * y - A * z, B * x * z + A * y],
            [B * x * y + A * z, 1.0 - B * (x * x + z * z), B * y * z - A * x],
            [B * x * z - A * y, B * y * z + A * x, 1.0 - B * (x * x + y * y)],
        ]])  # fmt: skip
    a2 = np.sum(w * w, axis=1)
    a = np.sqrt(a2)
    small = a < 1e-4
    safe = np.where(small, 1.0, a)
    A = np.where(small, 1.0 - a2 / 6.0, np.sin(safe) / safe)
    B = np.where(small, 0.5 - a2 / 24.0, (1.0 - np.cos(safe)) / (safe * safe))
    x, y, z = w[:, 0], w[:, 1], w[:, 2]
    E = np.empty((w.shape[0], 3, 3))
    E[:, 0, 0] = 1.0 - B * (y * y + z * z)
    E[:, 1, 1] = 1.0 - B * (x * x + z * z)
    E[:, 2, 2] = 1.0 - B * (x * x + y * y)
    bxy, bxz, byz = B * x * y, B * x * z, B * y * z
    E[:, 0, 1], E[:, 1, 0] = bxy - A * z, bxy + A * z
    E[:, 0, 2], E[:, 2, 0] = bxz + A * y, bxz - A * y
    E[:, 1, 2], E[:, 2, 1] = byz - A * x, byz + A * x
    return E


@dataclass(frozen=True)
class Fit:
    """End points of S refinements: poses, chi2 (sum of weighted squared residuals)."""

    R: FloatArray  # (S, 3, 3)
    T: FloatArray  # (S, 3)
    chi2: FloatArray  # (S,) with the weights of the start
    converged: NDArray[np.bool_]  # (S,)
    fan_side_ok: NDArray[np.bool_]  # (S,) every crossing on its fan's side
    weight_drift: FloatArray  # (S,) max |sigma_end / sigma_start - 1| over the rows
    iterations: int
    #: `Rows.evaluate` at the end points (q (S, N, 3), r and levers (S, N)): what a caller
    #: evaluating the model there (the covariance) would otherwise compute again.
    q: FloatArray
    r: FloatArray
    lever: FloatArray
    #: One start with the a-priori weights (the hot path): the weighted centred Jacobian
    #: (N, 6), the centroid (3,) and the weighted residuals (N,) at the end point, weighed
    #: there (`Rows.weighted_jacobian`'s), which the covariance takes.
    end_system: tuple[FloatArray, FloatArray, FloatArray] | None = None


class Rows:
    """Per-row constants of one PlaneSet and its receivers, built once per problem.

    ``p_rows`` (N, 3) is the object-frame position of each row's receiver.
    Where the planes' noise is partly shared by a revolution (``planes.jitter``),
    residuals and Jacobian are whitened (`revolution_noise`): the weighted problem is
    then the generalised least-squares one.
    """

    def __init__(self, planes: PlaneSet, p_rows: FloatArray) -> None:
        n = p_rows.shape[0]
        self.p = np.asarray(p_rows, dtype=np.float64)  # the compiled loop reads doubles
        #: ``-t . o`` per row: a lever is ``t . q`` plus this.
        self.tangent_offsets: FloatArray = -np.einsum("ij,ij->i", planes.pivots, planes.tangents)
        self.planes = planes
        self.inv_n = 1.0 / n

    @cached_property
    def _model(self) -> tuple[FloatArray, FloatArray]:
        """Normals and tangents stacked (N, 3, 2), so that `evaluate` takes both dot products
        of a row in one einsum, and their constants (N, 2): ``d`` and ``-t . o``; built when
        a numpy evaluation is first asked for (the compiled one-start loop has its own)."""
        n = self.p.shape[0]
        nt = np.empty((n, 3, 2))
        nt[..., 0] = self.planes.normals
        nt[..., 1] = self.planes.tangents
        const = np.empty((n, 2))
        const[:, 0] = self.planes.offsets
        const[:, 1] = self.tangent_offsets
        return nt, const

    @cached_property
    def _jacobian_map(self) -> tuple[FloatArray, FloatArray]:
        """Jacobian row = [a x n_k, n_k] with a = q - c: one einsum with a constant (N, 3, 6)
        map (a x n = -[n]x a) and a constant (N, 6) offset; built when a numpy Jacobian is
        first asked for (the compiled one-start loop has its own)."""
        normals = self.planes.normals
        n = normals.shape[0]
        jac_map = np.zeros((n, 3, 6))  # [k, j, i]: coefficient of a_j in (a x n_k)_i
        jac_map.reshape(n, 18)[:, _JAC_SLOTS] = normals[:, _JAC_SOURCES] * _JAC_SIGNS
        jac_const = np.zeros((n, 6))
        jac_const[:, 3:] = normals
        return jac_map, jac_const

    def evaluate(
        self, R: FloatArray, T: FloatArray
    ) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Global points q, residuals r (mm) and levers t.(q - o) (mm/rad), for S poses."""
        nt, const = self._model
        q = self.p @ R.transpose(0, 2, 1) + T[:, None, :]
        m = np.einsum("sni,nik->snk", q, nt) + const
        return q, m[..., 0], m[..., 1]

    def sigma(self, lever: FloatArray) -> FloatArray:
        """A-priori (marginal) 1-sigma of each residual (mm) from its lever."""
        out: FloatArray = self.planes.sigma_theta_rad * np.abs(lever)
        return out

    @cached_property
    def apriori(self) -> tuple[FloatArray, bool, NDArray[np.int64], FloatArray, FloatArray]:
        """The rows' a-priori weighing at any pose, for the compiled fit
        (`revolution_noise.apriori_weighing`)."""
        return apriori_weighing(self.planes.jitter, self.planes.sigma_theta_rad)

    def weights(self, lever: FloatArray, s: FloatArray, *, raised: bool = False) -> RowWeights:
        """How the rows at ``lever`` with sigmas ``s`` are weighed (``raised``: above the
        a-priori ones): whitened where they share a revolution's noise, else by s."""
        return row_noise(self.planes.jitter, lever, s, raised=raised)

    def jacobian(self, q: FloatArray, weights: RowWeights) -> tuple[FloatArray, FloatArray]:
        """Weighted centred Jacobian (S, N, 6) and the centroid c (S, 3)."""
        c = q.sum(axis=1) * self.inv_n
        jac_map, jac_const = self._jacobian_map
        J = np.einsum("snj,njk->snk", q - c[:, None, :], jac_map) + jac_const
        return weights.jacobian(J), c

    def weighted_jacobian(
        self,
        R: FloatArray,
        T: FloatArray,
        evaluated: tuple[FloatArray, FloatArray, FloatArray] | None = None,
    ) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        """At one pose, sigma there: weighted Jacobian (N, 6), centroid (3,), residuals r
        (mm) and weighted residuals z (N,) (whitened where the rows share noise); compiled
        (`_lm_kernel.weighted_system`), as `jacobian` and `RowWeights.residuals` give them.

        ``evaluated`` is ``evaluate(R[None], T[None])`` when the caller has it already
        (a `Fit`'s end point), which saves computing it again.
        """
        q, r, lev = self.evaluate(R[None], T[None]) if evaluated is None else evaluated
        work, c = np.empty((q.shape[1], 8)), np.empty(3)
        weighted_system(
            q[0], self.planes.normals, r[0], *self.weights(lev, self.sigma(lev)).factors(),
            work, c,
        )  # fmt: skip
        return work[:, :6], c, r[0], work[:, 6]


def refine(
    rows: Rows,
    R0: FloatArray,
    T0: FloatArray,
    *,
    radius_mm: float,
    max_iter: int = 50,
    lambda0: float = 1e-6,
    sigma: FloatArray | None = None,
) -> Fit:
    """Refine S start poses ``(R0 (S,3,3), T0 (S,3))``, sigma fixed at the starts.

    ``radius_mm`` is the receivers' RMS radius (turns a rotation step into mm).
    ``sigma`` (N,) or (S, N) replaces the a-priori sigma at the starts (the robust
    path passes sigma inflated by its loss weights).
    """
    if R0.shape[0] == 1 and sigma is None:
        return _fit_one(rows, R0[0], T0[0], radius_mm, max_iter, lambda0)
    R, T = R0.copy(), T0.copy()
    q, r, lev = rows.evaluate(R, T)
    s_start = rows.sigma(lev)
    s0 = s_start if sigma is None else np.broadcast_to(sigma, s_start.shape)
    weights = rows.weights(lev, s0, raised=sigma is not None)
    loop = _refine_one if R.shape[0] == 1 else _refine_batch
    return loop(Start(rows, R, T, q, r, lev, s_start, weights), radius_mm, max_iter, lambda0)


class Start(NamedTuple):
    """Where `refine`'s iteration starts: the poses (S), the model evaluated there
    (points q, residuals r, levers), the a-priori sigma there and the weighting of the
    rows, fixed at the starts."""

    rows: Rows
    R: FloatArray
    T: FloatArray
    q: FloatArray
    r: FloatArray
    lev: FloatArray
    s_start: FloatArray
    weights: RowWeights


def _refine_batch(start: Start, radius_mm: float, max_iter: int, lambda0: float) -> Fit:
    """`refine`'s iteration for S starts."""
    rows, R, T, q, r, lev, s_start, weights = start
    rw = weights.residuals(r)
    chi2 = np.sum(rw * rw, axis=1)
    lam = np.full(R.shape[0], lambda0)
    done = np.zeros(R.shape[0], dtype=bool)
    it = 0
    for it in range(1, max_iter + 1):  # noqa: B007 (the count is reported)
        dx, c = _step(rows, q, rw, weights, lam[:, None, None])
        if done.any():
            dx[done] = 0.0
        w, dt = dx[:, :3], dx[:, 3:]
        step_mm = np.sqrt(np.sum(w * w, axis=1)) * radius_mm + np.sqrt(np.sum(dt * dt, axis=1))
        Rn, Tn = _moved(R, T, c, w, dt)
        qn, rn, levn = rows.evaluate(Rn, Tn)
        rwn = weights.residuals(rn)
        chi2n = np.sum(rwn * rwn, axis=1)
        accept = (chi2n <= chi2 * (1.0 + 1e-12) + 1e-30) & ~done
        if accept.all():  # no masking needed
            R, T, q, r, rw, lev, chi2 = Rn, Tn, qn, rn, rwn, levn, chi2n
        else:
            a2, a3 = accept[:, None], accept[:, None, None]
            for old, new, mask in (
                (R, Rn, a3), (T, Tn, a2), (q, qn, a3), (r, rn, a2), (rw, rwn, a2),
                (lev, levn, a2), (chi2, chi2n, accept),
            ):
                np.copyto(old, new, where=mask)
        lam = np.where(accept, np.maximum(lam * 0.1, LAMBDA_MIN), np.minimum(lam * 10, LAMBDA_MAX))
        done |= (step_mm < STEP_TOL_MM) & accept | (step_mm < ROUNDING_STEP_MM)
        if done.all():
            break
    drift = np.abs(rows.sigma(lev) / s_start - 1.0).max(axis=1)
    return Fit(R, T, chi2, done, np.all(lev < 0.0, axis=1), drift, it, q, r, lev)


def _fit_one(
    rows: Rows, R0: FloatArray, T0: FloatArray, radius_mm: float, max_iter: int, lambda0: float
) -> Fit:
    """`refine` for one start with the a-priori weights (the hot path): the batched loop's
    iteration for that start, compiled with its weights and the weighted system at the
    end point (`_lm_kernel.fit_one`), the same to rounding (the tests compare them)."""
    R, T, q, r, lev = _one_start(rows, R0, T0)
    planes, n = rows.planes, rows.p.shape[0]
    work, c = np.empty((n, 16)), np.empty(3)
    outcome = fit_one(
        rows.p, planes.normals, planes.offsets, planes.tangents, rows.tangent_offsets,
        *rows.apriori, R, T, q[0], r[0], lev[0], radius_mm, max_iter, lambda0, work, c,
        STEP_TOL_MM, ROUNDING_STEP_MM, LAMBDA_MIN, LAMBDA_MAX,
    )  # fmt: skip
    return _one_fit(R, T, q, r, lev, outcome, (work[:, :6], c, work[:, 6]))


def _refine_one(start: Start, radius_mm: float, max_iter: int, lambda0: float) -> Fit:
    """`refine` for one start with given weights (robust IRLS's): the batched loop's
    iteration for that start, compiled (`_lm_kernel.refine_one`), the same to rounding
    (the tests compare them)."""
    rows = start.rows
    R, T, q, r, lev = _one_start(rows, start.R[0], start.T[0])
    planes, n = rows.planes, rows.p.shape[0]
    outcome = refine_one(
        rows.p, planes.normals, planes.offsets, planes.tangents, rows.tangent_offsets,
        *start.weights.factors(), R, T, q[0], r[0], lev[0], radius_mm, max_iter, lambda0,
        np.empty((n, 15)), STEP_TOL_MM, ROUNDING_STEP_MM, LAMBDA_MIN, LAMBDA_MAX,
    )  # fmt: skip
    return _one_fit(R, T, q, r, lev, outcome)


def _one_start(
    rows: Rows, R0: FloatArray, T0: FloatArray
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray]:
    """The pose the compiled loop refines in place, and room for the model it leaves at
    the end point (q (1, N, 3), r and levers (1, N))."""
    n = rows.p.shape[0]
    return R0.copy(), T0.copy(), np.empty((1, n, 3)), np.empty((1, n)), np.empty((1, n))


def _one_fit(
    R: FloatArray,
    T: FloatArray,
    q: FloatArray,
    r: FloatArray,
    lev: FloatArray,
    outcome: tuple[float, bool, int, float, bool],
    end_system: tuple[FloatArray, FloatArray, FloatArray] | None = None,
) -> Fit:
    """The `Fit` of one start from what the compiled loop returned."""
    chi2, done, it, drift, fan_side = outcome
    return Fit(
        R[None], T[None], np.array([chi2]), np.array([done]), np.array([fan_side]),
        np.array([drift]), it, q, r, lev, end_system,
    )  # fmt: skip


def _step(
    rows: Rows,
    q: FloatArray,
    rw: FloatArray,
    weights: RowWeights,
    lam: FloatArray | float,
) -> tuple[NDArray[np.floating[Any]], FloatArray]:
    """The damped Gauss-Newton step dx (S, 6) at the points q, and the centroid c (S, 3)."""
    Jw, c = rows.jacobian(q, weights)
    JwT = Jw.transpose(0, 2, 1)
    Hd = (JwT @ Jw) * (1.0 + lam * _MARQUARDT)
    return -np.linalg.solve(Hd, JwT @ rw[..., None])[..., 0], c


def _moved(
    R: FloatArray,
    T: FloatArray,
    c: FloatArray,
    w: NDArray[np.floating[Any]],
    dt: NDArray[np.floating[Any]],
) -> tuple[FloatArray, FloatArray]:
    """The poses after the steps (w, dt): rotation w about the centroid c, then dt."""
    E = exp_so3(w)
    Tn: FloatArray = (E @ (T - c)[..., None])[..., 0] + c + dt
    return E @ R, Tn
