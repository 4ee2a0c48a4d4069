"""Sparse bundle adjustment over every plane crossing of a calibration session.

Unknowns: the extrinsics of every transmitter except the reference (or of all
of them when control points fix the gauge), every point (bar ends, control
receivers) and optionally the intrinsics. Residuals, all dimensionless
(divided by their 1-sigma):

* one per crossing: the scan-angle error ``f / (g sigma_theta)`` with
  ``f = (Rz(theta) n_p) . x_t + d_p`` (point-to-plane distance, mm) and
  ``g = df/dtheta`` (mm/rad), the exact first-order angle error;
* one per bar position: ``(|X_a - X_b| - L) / sigma_L``;
* three per control point: ``(X - X_known) / sigma``.

Rotations are ``R = exp([w]x) R0`` (w: a rotation about the *gauge-frame* axes,
rad, the same left perturbation the pose covariance uses), so the
covariance of ``(w, T)`` is directly the reported uncertainty. Intrinsics,
when refined: the tilt of n1 about its horizontal in-plane direction (keeps
n1_x = 0, the frame convention), tilt and azimuth of n2, and delta_d; the
azimuth of n1 and the origin on the spin axis are the frame's definition.

The Jacobian is analytic and sparse (one 3-block for the point, one 6-block
for the transmitter, one 4-block for its intrinsics per row), which
`scipy.optimize.least_squares` uses directly (``trf`` with ``lsmr``); the
derivative of g is neglected (second order in the residual).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from wmps_acq.calibration.bearings import rotated
from wmps_acq.calibration.chain import plane_normal_sums, planes_fix
from wmps_acq.calibration.model import CalibrationProblem, Intrinsics
from wmps_acq.calibration.sparse import assemble_blocks, held_response, leading_covariance
from wmps_acq.errors import CalibrationError
from wmps_acq.geometry import (
    INTRINSIC_NAMES,
    FloatArray,
    IntArray,
    intrinsic_directions,
    parameter_rows,
)
from wmps_acq.so3 import left_jacobian, skew

#: Robust loss scale: residuals beyond this many sigma are down-weighted (soft L1).
ROBUST_SCALE = 3.0
#: After the robust solve, crossings beyond this many sigma are rejected as outliers.
OUTLIER_SIGMA = 5.0
#: Tolerance of the first plain stage: it only has to bring the initial solution close.
START_TOL = 1e-4
#: Tolerance of the robust stage. It must converge to separate the outliers: stopped at
#: 1e-4, ``trf`` ended on its step-size test after ~10 evaluations, still near the plain
#: solution that smears one gross outlier over a hundred good crossings, and those were
#: then rejected too (one reflected crossing left a bar end undetermined, the session
#: refused as singular).
ROBUST_TOL = 1e-8
FINAL_TOL = 1e-10
#: Re-solves after setting outliers aside, at most (the set is usually stable after one).
MAX_SNOOPING_ROUNDS = 4
#: Tolerance of the inner sparse solver: loose steps cost far more outer iterations.
LSMR_TOL = 1e-12
#: Intrinsic parameters per transmitter when refined.
N_INTRINSIC = len(INTRINSIC_NAMES)

_Z = np.array([0.0, 0.0, 1.0])


@dataclass(frozen=True)
class BundleResult:
    """Adjusted session in the gauge frame.

    ``extrinsic_covariance`` is the joint covariance (6K x 6K) of every transmitter's
    (rotation about the gauge x, y, z axes in rad, translation in mm), six rows per
    transmitter in their order (zero for a fixed reference), and ``covariance[k]``
    transmitter k's own 6x6 of it; ``intrinsic_std[k]`` the 1-sigma of
    `INTRINSIC_NAMES` (None when not refined), and ``calibration_covariance`` (10K x
    10K, None when not refined) the joint one of both, per transmitter its six
    extrinsics then its four intrinsics. ``intrinsic_response`` (6K x 4K, None when
    refined): how the extrinsics absorbed an error of the held intrinsics.
    ``angle_residuals`` are the crossings' scan-angle residuals (rad) and
    ``distance_residuals`` the point-to-plane distances (mm), NaN for crossings not
    adjusted; ``used`` marks the crossings kept (the rest were outliers).
    ``sigma0`` is the a-posteriori standard deviation of unit weight.
    """

    R: FloatArray
    T: FloatArray
    intrinsics: Intrinsics
    points: FloatArray
    extrinsic_covariance: FloatArray
    intrinsic_std: FloatArray | None
    calibration_covariance: FloatArray | None
    intrinsic_response: FloatArray | None
    angle_residuals: FloatArray
    distance_residuals: FloatArray
    used: NDArray[np.bool_]
    sigma0: float
    n_evaluations: int

    @property
    def covariance(self) -> FloatArray:
        """(K, 6, 6): each transmitter's own block of `extrinsic_covariance`."""
        K = len(self.R)
        blocks = self.extrinsic_covariance.reshape(K, 6, K, 6)
        out: FloatArray = blocks[np.arange(K), :, np.arange(K), :]
        return out


class _Adjustment:
    """The parameter layout, residuals and Jacobian of one problem (a private helper)."""

    def __init__(
        self, problem: CalibrationProblem, R0: FloatArray, refine_intrinsics: bool,
        points: FloatArray,
    ) -> None:
        self.problem = problem
        self.R0 = R0
        self.refine = refine_intrinsics
        K = len(problem.intrinsics)
        if problem.control is None:
            self.free = np.array([k for k in range(K) if k != problem.reference], dtype=np.int64)
        else:
            self.free = np.arange(K)
        self.tx_col = np.full(K, -1)
        self.tx_col[self.free] = 6 * np.arange(len(self.free))
        n_ext = 6 * len(self.free)
        self.intr_col = n_ext + N_INTRINSIC * np.arange(K) if refine_intrinsics else np.full(K, -1)
        n_fixed = n_ext + (N_INTRINSIC * K if refine_intrinsics else 0)
        located = np.all(np.isfinite(points), axis=1)
        self.point_col = np.full(problem.n_points, -1)
        self.point_col[located] = n_fixed + 3 * np.arange(int(located.sum()))
        self.n_params = n_fixed + 3 * int(located.sum())
        self.n_fixed = n_fixed
        self.basis = intrinsic_directions(problem.intrinsics.normals)
        self.bar = np.flatnonzero(located[problem.bar_a] & located[problem.bar_b])
        self.control = (
            np.zeros(0, dtype=np.int64) if problem.control is None
            else np.flatnonzero(located[problem.control.point])
        )
        self._cache: tuple[bytes, dict[str, FloatArray]] | None = None
        self.set_crossings(self.candidates())

    def candidates(self) -> IntArray:
        """Rows of every crossing of an adjusted point (the outlier tests choose among them)."""
        return np.flatnonzero(self.point_col[self.problem.crossings.point] >= 0)

    def set_crossings(self, rows: IntArray) -> None:
        """Use only the crossings of ``rows``."""
        self.rows = rows
        self._cache = None

    def rebase(self, x: FloatArray) -> FloatArray:
        """Move the rotations into R0 so that w = 0 at ``x`` (the covariance's frame)."""
        w = self.unpack(x)[0]
        self.R0 = self.rotations(w)
        x = x.copy()
        x[: 6 * len(self.free)].reshape(-1, 6)[:, :3] = 0.0
        self._cache = None
        return x

    def pack(
        self, T: FloatArray, points: FloatArray, intrinsic_offsets: FloatArray | None = None
    ) -> FloatArray:
        """Parameter vector at w = 0 (rotations are R0), intrinsics at their start values
        plus ``intrinsic_offsets`` (K, 4) when given."""
        x = np.zeros(self.n_params)
        for k in self.free:
            x[self.tx_col[k] + 3 : self.tx_col[k] + 6] = T[k]
        if self.refine and intrinsic_offsets is not None:
            x[6 * len(self.free) : self.n_fixed] = intrinsic_offsets.ravel()
        ok = self.point_col >= 0
        x[self.point_col[ok][:, None] + np.arange(3)] = points[ok]
        return x

    def unpack(self, x: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        """``(w, T, intrinsic offsets (K, 4), points)``; fixed transmitters have w = T = 0."""
        K = len(self.problem.intrinsics)
        w, T = np.zeros((K, 3)), np.zeros((K, 3))
        ext = x[: 6 * len(self.free)].reshape(-1, 6)
        w[self.free], T[self.free] = ext[:, :3], ext[:, 3:]
        a = x[6 * len(self.free) : self.n_fixed].reshape(-1, N_INTRINSIC) if self.refine else (
            np.zeros((K, N_INTRINSIC)))
        points = np.full((self.problem.n_points, 3), np.nan)
        ok = self.point_col >= 0
        points[ok] = x[self.point_col[ok][:, None] + np.arange(3)]
        return w, T, a, points

    def intrinsics_at(self, a: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        """``(normals (K, 2, 3), unnormalised norms (K, 2), delta_d (K,))`` for offsets a."""
        n0 = self.problem.intrinsics.normals
        u = n0.copy()
        u[:, 0] += a[:, 0:1] * self.basis[:, 0]
        u[:, 1] += a[:, 1:2] * self.basis[:, 1] + a[:, 2:3] * self.basis[:, 2]
        norms = np.linalg.norm(u, axis=-1)
        return u / norms[..., None], norms, self.problem.intrinsics.delta_d_mm + a[:, 3]

    def rotations(self, w: FloatArray) -> FloatArray:
        """``R = exp([w]x) R0``, (K, 3, 3)."""
        rotations: FloatArray = Rotation.from_rotvec(w).as_matrix() @ self.R0
        return rotations

    def evaluate(self, x: FloatArray) -> dict[str, FloatArray]:
        """Every intermediate the residuals and the Jacobian share (cached per x)."""
        key = x.tobytes()
        if self._cache is not None and self._cache[0] == key:
            return self._cache[1]
        w, T, a, points = self.unpack(x)
        normals, norms, delta_d = self.intrinsics_at(a)
        c = self.problem.crossings
        i = self.rows
        k, p = c.transmitter[i], c.plane[i]
        R = self.rotations(w)
        z = np.einsum("nij,nj->ni", Rotation.from_rotvec(-w).as_matrix()[k], points[c.point[i]]
                      - T[k])
        x_t = np.einsum("nji,nj->ni", self.R0[k], z)
        n = normals[k, p]
        m = rotated(n, c.theta[i])
        tangent = rotated(np.cross(_Z, n), c.theta[i])
        d = np.where(p == 1, n[:, 2] * delta_d[k], 0.0)
        f = np.einsum("ij,ij->i", m, x_t) + d
        g = np.einsum("ij,ij->i", tangent, x_t)
        out = {"R": R, "T": T, "w": w, "points": points, "normals": normals, "norms": norms,
               "delta_d": delta_d, "z": z, "x_t": x_t, "n": n, "m": m, "f": f, "g": g}
        self._cache = (key, out)
        return out

    def residuals(self, x: FloatArray) -> FloatArray:
        e = self.evaluate(x)
        c = self.problem.crossings
        parts = [e["f"] / (e["g"] * c.sigma_theta[self.rows])]
        pts = e["points"]
        pr = self.problem
        if len(self.bar):
            length = np.linalg.norm(pts[pr.bar_a[self.bar]] - pts[pr.bar_b[self.bar]], axis=1)
            parts.append((length - pr.bar_length_mm) / pr.bar_sigma_mm)
        if pr.control is not None and len(self.control):
            ctl = pr.control
            diff = pts[ctl.point[self.control]] - ctl.xyz_mm[self.control]
            parts.append((diff / ctl.sigma_mm[self.control, None]).ravel())
        return np.concatenate(parts)

    def jacobian(self, x: FloatArray) -> sp.csr_matrix:
        e = self.evaluate(x)
        pr = self.problem
        c = pr.crossings
        i = self.rows
        k, p = c.transmitter[i], c.plane[i]
        scale = 1.0 / (e["g"] * c.sigma_theta[i])
        m_g = np.einsum("nij,nj->ni", e["R"][k], e["m"])
        # df/dw = (R0 m)^T [z]x J_l(-w)
        r0m = np.einsum("nij,nj->ni", self.R0[k], e["m"])
        jl = left_jacobian(-e["w"])[k]
        df_dw = np.einsum("ni,nij,njk->nk", r0m, skew(e["z"]), jl)
        blocks: list[tuple[IntArray, IntArray, FloatArray]] = []
        rows = np.arange(len(i))
        blocks.append((rows, self.point_col[c.point[i]], m_g * scale[:, None]))
        ext = np.concatenate([df_dw, -m_g], 1) * scale[:, None]
        blocks.append((rows, self.tx_col[k], ext))
        if self.refine:
            y = rotated(e["x_t"], -c.theta[i])
            df_dn = y + np.where(p == 1, e["delta_d"][k], 0.0)[:, None] * _Z
            n = e["n"]
            proj = df_dn - np.einsum("ni,ni->n", df_dn, n)[:, None] * n
            proj /= e["norms"][k, p][:, None]
            basis = self.basis[k]
            d_int = np.zeros((len(i), N_INTRINSIC))
            d_int[:, 0] = np.where(p == 0, np.einsum("ni,ni->n", proj, basis[:, 0]), 0.0)
            d_int[:, 1] = np.where(p == 1, np.einsum("ni,ni->n", proj, basis[:, 1]), 0.0)
            d_int[:, 2] = np.where(p == 1, np.einsum("ni,ni->n", proj, basis[:, 2]), 0.0)
            d_int[:, 3] = np.where(p == 1, n[:, 2], 0.0)
            blocks.append((rows, self.intr_col[k], d_int * scale[:, None]))
        n_rows = len(i)
        pts = e["points"]
        if len(self.bar):
            a, b = pr.bar_a[self.bar], pr.bar_b[self.bar]
            u = pts[a] - pts[b]
            u /= np.linalg.norm(u, axis=1, keepdims=True) * pr.bar_sigma_mm
            bar_rows = n_rows + np.arange(len(self.bar))
            blocks.append((bar_rows, self.point_col[a], u))
            blocks.append((bar_rows, self.point_col[b], -u))
            n_rows += len(self.bar)
        if pr.control is not None and len(self.control):
            ctl = pr.control
            sel = self.control
            ctl_rows = n_rows + 3 * np.arange(len(sel))
            inv = 1.0 / ctl.sigma_mm[sel]
            for axis in range(3):
                vals = np.zeros((len(sel), 3))
                vals[:, axis] = inv
                blocks.append((ctl_rows + axis, self.point_col[ctl.point[sel]], vals))
            n_rows += 3 * len(sel)
        return assemble_blocks(blocks, n_rows, self.n_params)


def adjust(
    problem: CalibrationProblem,
    R_init: FloatArray,
    T_init: FloatArray,
    points_init: FloatArray,
    *,
    refine_intrinsics: bool = False,
) -> BundleResult:
    """Bundle-adjust a session from an initial solution in the gauge frame.

    Intrinsics held (not refined) are uncertain all the same (a maker's certificate, an
    earlier refinement), and the adjusted extrinsics absorb part of their error:
    `BundleResult.intrinsic_response` says how (`_intrinsic_response`).

    Plain least squares from the initial solution, then a robust (soft L1)
    solve; then crossings beyond `OUTLIER_SIGMA` are set aside and the plain
    problem re-solved, re-admitting crossings that fit again, until the set is
    stable (data snooping). A point whose kept planes no longer fix it is left
    out with its crossings and bar length. The covariance ``(J^T J)^-1`` is then
    that of a Gaussian fit; it is scaled by ``sigma0^2`` when the residuals are
    larger than their stated sigma.
    """
    adj = _Adjustment(problem, R_init, refine_intrinsics, points_init)
    if len(adj.rows) < adj.n_params:
        raise CalibrationError(
            f"{len(adj.rows)} plane crossings cannot determine {adj.n_params} unknowns"
        )
    x, n_eval = _solve(adj, adj.pack(T_init, points_init), "linear", START_TOL, 0)
    x, n_eval = _solve(adj, x, "soft_l1", ROBUST_TOL, n_eval)
    rows = _inliers(adj, x)
    for _ in range(MAX_SNOOPING_ROUNDS):  # exhausted: the last set solved is kept
        adj.set_crossings(rows)
        adj, x = _without_undetermined(adj, x)
        x, n_eval = _solve(adj, x, "linear", FINAL_TOL, n_eval)
        rows = _inliers(adj, x)
        if np.array_equal(rows, adj.rows):
            break
    x = adj.rebase(x)
    _, T, a, points = adj.unpack(x)
    residuals = adj.residuals(x)
    dof = max(len(residuals) - adj.n_params, 1)
    sigma0 = float(np.sqrt(residuals @ residuals / dof))
    J = adj.jacobian(x)
    cov_fixed = leading_covariance(J, adj.n_fixed) * max(1.0, sigma0**2)
    cov_fixed += _bar_length_covariance(adj, J)
    K = len(problem.intrinsics)
    # the free transmitters' columns are the leading ones, six each in their order
    rows = parameter_rows(adj.free, 6, 6)
    covariance = np.zeros((6 * K, 6 * K))
    covariance[np.ix_(rows, rows)] = cov_fixed[: rows.size, : rows.size]
    intrinsic_std = joint = response = None
    normals, _, delta_d = adj.intrinsics_at(a)
    if refine_intrinsics:
        diag = np.sqrt(np.diag(cov_fixed)[6 * len(adj.free) :])
        intrinsic_std = diag.reshape(K, N_INTRINSIC)
        joint = _joint_covariance(cov_fixed, adj.free, K)
    else:
        response = _intrinsic_response(adj, x)
    e = adj.evaluate(x)
    angle = np.full(len(problem.crossings), np.nan)
    angle[adj.rows] = e["f"] / e["g"]
    distance = np.full(len(problem.crossings), np.nan)
    distance[adj.rows] = e["f"]
    used = np.zeros(len(problem.crossings), dtype=bool)
    used[adj.rows] = True
    return BundleResult(
        R=adj.R0, T=T, intrinsics=Intrinsics(problem.intrinsics.ids, normals, delta_d),
        points=points, extrinsic_covariance=covariance, intrinsic_std=intrinsic_std,
        calibration_covariance=joint, intrinsic_response=response,
        angle_residuals=angle, distance_residuals=distance, used=used, sigma0=sigma0,
        n_evaluations=n_eval,
    )


def _solve(adj: _Adjustment, x: FloatArray, loss: str, tol: float, n_eval: int
           ) -> tuple[FloatArray, int]:
    """One ``least_squares`` run over the adjustment's crossings; the solution and the
    running count of evaluations."""
    sol = least_squares(
        adj.residuals, x, jac=adj.jacobian, method="trf", loss=loss, f_scale=ROBUST_SCALE,
        x_scale="jac", tr_solver="lsmr", xtol=tol, ftol=tol, gtol=tol,
        tr_options={"atol": LSMR_TOL, "btol": LSMR_TOL},
    )
    solution: FloatArray = sol.x
    return solution, n_eval + int(sol.nfev)


def _inliers(adj: _Adjustment, x: FloatArray) -> IntArray:
    """Rows of the candidate crossings within `OUTLIER_SIGMA` at ``x`` (the adjustment's
    own selection is left as it was)."""
    kept = adj.rows
    candidates = adj.candidates()
    adj.set_crossings(candidates)
    r = adj.residuals(x)[: len(candidates)]
    adj.set_crossings(kept)
    inliers: IntArray = candidates[np.abs(r) <= OUTLIER_SIGMA]
    return inliers


def _without_undetermined(adj: _Adjustment, x: FloatArray) -> tuple[_Adjustment, FloatArray]:
    """The adjustment without the points whose kept planes no longer fix all three
    coordinates, and its parameters (unchanged when there are none).

    Outlier rejection can take most crossings of one bar end (a reflected one smears
    over the point's few crossings); its bar length alone does not fix it, so the
    normal matrix would be singular and the whole session refused. Such a point is
    dropped, as the initialisation drops one that its planes never fixed
    (`chain.planes_fix`), with its bar length; its crossings count as rejected.
    A control point stays: its known coordinates fix it.
    """
    e = adj.evaluate(x)
    c = adj.problem.crossings
    i = adj.rows
    normals = np.einsum("nij,nj->ni", e["R"][c.transmitter[i]], e["m"])
    sums = plane_normal_sums(c.point[i], normals, adj.problem.n_points)
    lost = (adj.point_col >= 0) & ~planes_fix(sums)
    if adj.problem.control is not None:
        lost[adj.problem.control.point] = False  # their known coordinates fix them
    if not lost.any():
        return adj, x
    w, T, a, points = adj.unpack(x)
    points[lost] = np.nan
    reduced = _Adjustment(adj.problem, adj.rotations(w), adj.refine, points)
    reduced.set_crossings(i[~lost[c.point[i]]])
    return reduced, reduced.pack(T, points, a)


def _intrinsic_response(adj: _Adjustment, x: FloatArray) -> FloatArray:
    """(6K x 4K): how the adjusted extrinsics absorb an error of the held intrinsics,
    ``de = M di`` (the points re-estimated too), per transmitter its six rows (zero for a
    fixed reference) and its four columns; from the Jacobian of the same adjustment with
    the intrinsics free, at the same solution. Over generated sessions with the
    intrinsics off by a draw from their stated covariance S, ``[[C_e + M S M^T, M S],
    [S M^T, S]]`` gave NEES 5.45-5.89 where S taken as independent of the extrinsics
    gave 20-37 (docs/calibration.md)."""
    _, T, _, points = adj.unpack(x)
    free = _Adjustment(adj.problem, adj.R0, True, points)
    free.set_crossings(adj.rows)
    K = len(adj.problem.intrinsics)
    J = free.jacobian(free.pack(T, points, np.zeros((K, N_INTRINSIC))))
    M = held_response(J, 6 * len(adj.free), free.n_fixed)
    out = np.zeros((6 * K, N_INTRINSIC * K))
    out[parameter_rows(adj.free, 6, 6)] = M
    return out


def _bar_length_covariance(adj: _Adjustment, J: sp.csr_matrix) -> FloatArray:
    """What the bar length's own 1-sigma (its certificate, shared by every position) does
    to the leading parameters: ``m m^T std^2``, m their response to the length (the points
    re-estimated), from J with the length as one more column held between them and the
    points. The per-position sigma averages down over the positions, this does not: a
    1200 mm bar 0.01 mm off (8 ppm) put transmitters 6 m away 9 of their sigmas off
    (NEES 126 for 18 parameters, four transmitters and 40 positions)."""
    pr = adj.problem
    if pr.bar_length_std_mm == 0.0 or not len(adj.bar):
        return np.zeros((adj.n_fixed, adj.n_fixed))
    bar_rows = len(adj.rows) + np.arange(len(adj.bar))  # `residuals`: after the crossings
    d_length = sp.csr_matrix(
        (np.full(len(adj.bar), -1.0 / pr.bar_sigma_mm), (bar_rows, np.zeros(len(adj.bar)))),
        shape=(J.shape[0], 1),
    )
    held = sp.hstack([J[:, : adj.n_fixed], d_length, J[:, adj.n_fixed :]], format="csr")
    m = held_response(held, adj.n_fixed, adj.n_fixed + 1)
    covariance: FloatArray = (m @ m.T) * pr.bar_length_std_mm**2
    return covariance


def _joint_covariance(cov_fixed: FloatArray, free: IntArray, K: int) -> FloatArray:
    """(10K, 10K) of the adjustment's leading covariance (the free transmitters' six
    each, then every transmitter's four intrinsics): per transmitter its six extrinsics
    (zero for a fixed reference) then its intrinsics."""
    P = 6 + N_INTRINSIC
    source = np.concatenate([np.arange(6 * len(free)), 6 * len(free) + np.arange(N_INTRINSIC * K)])
    target = np.concatenate(
        [parameter_rows(free, P, 6), parameter_rows(np.arange(K), P, N_INTRINSIC, first=6)]
    )
    out = np.zeros((P * K, P * K))
    out[np.ix_(target, target)] = cov_fixed[np.ix_(source, source)]
    return out
