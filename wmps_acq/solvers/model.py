"""The measurement model shared by the solvers: residuals, noise, Jacobians, covariance.

A plane crossing k gives the residual ``r_k = n_k . x + d_k`` (mm) for its receiver
at x (global). Its noise is angular: ``sigma_k = sigma_theta_k * |t_k . (x - o_k)|``
with ``t_k`` the plane's tangent (d n / d theta) and ``o_k`` the transmitter origin,
evaluated at the estimate. On the fan side ``t_k . (x - o_k) < 0`` (the head turns
toward the receiver), which the cold start uses to reject mirror roots.

Pose perturbations: internally the solvers perturb about the centroid ``c`` of the
receivers used (``x <- exp([w]x)(x - c) + c + dt``), which keeps the normal
matrix well scaled; `contract_covariance` maps to the service contract's
parametrisation ``(w, T)`` with ``R <- exp([w]x) R`` and T kept, i.e. a rotation
about the object's origin in global axes: ``dT = dt + [c - T]x w``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from scipy.special import chdtri

from wmps_acq.geometry import FloatArray, IntArray, PlaneSet
from wmps_acq.revolution_noise import RevolutionJitter
from wmps_acq.solvers._information_kernel import contract_into, information_into, scaled_condition

#: Default refusal threshold on the condition number of the scaled information matrix's
#: square root (rotation scaled by the receivers' RMS radius): beyond it one combination
#: of pose parameters is determined > 1e6 times worse than the best one.
MAX_CONDITION = 1e6
#: False-alarm probability of the chi2 consistency gate (per pose or point).
CHI2_ALPHA = 1e-6
#: The gate tolerates sigma_theta underestimated by up to 2x (variance factor 4).
VARIANCE_ALLOWANCE = 4.0
#: chi2 gate with no redundancy: an exact root fits to rounding, a false minimum does not.
MINIMAL_GATE = 1e-6
#: Smallest redundancy number ``r_i = 1 - h_i`` (`redundancy`) of a crossing that counts as
#: checked by the others. A bias ``b`` (in the row's sigma) on row i shows in its residual
#: only as ``r_i b``, its normalised (w-test) residual as ``sqrt(r_i) b``, so the minimal
#: detectable bias (Baarda) is ``delta0 / sqrt(r_i)``: with robust mode's outlier threshold
#: (6 sigma) and 80 % power (+0.84), ``delta0 = 6.84``, 21.6 sigma at r = 0.1 (0.012 deg
#: at 2 arcsec; reflections are 0.02 deg and more); at r = 0 no bias is detectable. A bias
#: just below it moves the estimate by up to ``sqrt((1 - r) / r) delta0`` of its own
#: 1-sigma (20.5 at r = 0.1, unbounded as r -> 0): r < 0.1 is the conventional limit
#: below which geodesy calls an observation uncontrolled.
MIN_REDUNDANCY = 0.1
#: ``delta0`` of `MIN_REDUNDANCY`'s derivation: outlier threshold plus the 80 % power quantile.
DETECTION_DELTA = 6.0 + 0.8416


@lru_cache(maxsize=256)
def chi2_gate(dof: int, alpha: float = CHI2_ALPHA) -> float:
    """Largest chi2 consistent with the noise model at false-alarm rate ``alpha``.

    ``scipy.special.chdtri`` is what ``scipy.stats.chi2.isf`` computes; importing
    ``scipy.stats`` for it cost every process (the service and each solver worker) ~0.4 s
    of its start (its distributions), which the service spends deaf to its inputs."""
    return float(chdtri(dof, alpha)) if dof > 0 else MINIMAL_GATE


def redundancy(
    Jw: FloatArray, cov: FloatArray, jitter: RevolutionJitter | None = None
) -> FloatArray:
    """Each row's redundancy number (Baarda): the share of an error on row i that the
    residuals show, ``r_i = sigma_i^2 [C^-1 Q_e C^-1]_ii`` with ``Q_e = C - J N^-1 J^T``
    the residuals' covariance, so that the minimal detectable bias on row i is
    ``delta0 sigma_i / sqrt(r_i)`` (`MIN_REDUNDANCY`). ``Jw`` (N, K) is the weighted
    (whitened, ``L J`` with ``L^T L = C^-1``) Jacobian at the a-priori sigmas and
    ``cov = (Jw^T Jw)^-1``.

    Rows each with its own noise: ``r_i = 1 - h_i``, h the leverage ``Jw_i cov Jw_i^T``;
    ``sum r_i = N - K``. r = 0: the row alone fixes a direction, fitted exactly whatever
    it says, so no test can expose an outlier on it. Where a revolution's noise is shared
    (``jitter``), a whitened row mixes its revolution's and its leverage is no row's
    own: then ``u_i = L e_i`` (the whitening's column i, rank-one per revolution:
    `RevolutionJitter.at`) gives ``r_i = sigma_i^2 (|u_i|^2 - (Jw^T u_i)^T cov (Jw^T u_i))``,
    with ``sigma_i^2 s_i^2 = 1 + rho_i^2`` (s the row's scaling), pose-independent, and
    ``|u_i|^2 / s_i^2 = 1 - rho_i^2 / (1 + a)``, a the sum of rho^2 over row i's revolution
    (``beta (2 - beta a) = 1 / (1 + a)``, `revolution_noise._beta`).

    The quadratic forms are ``sum((X @ cov) * X, 1)``: numpy's three-operand einsum takes
    three times as long on a cycle's ~100 rows.
    """
    if jitter is None:
        out: FloatArray = 1.0 - np.einsum("ij,ij->i", Jw @ cov, Jw)
        return out
    rho, beta_rho = jitter.rank_one
    members, rev = jitter.membership, jitter.revolution
    # u_i / s_i = e_i - rho_i (beta rho) restricted to row i's revolution
    per_rev = members.T @ (beta_rho[:, None] * Jw)  # (G, K)
    g = Jw - rho[:, None] * per_rev[rev]
    rho2 = rho * rho
    uu = 1.0 - rho2 / (1.0 + np.bincount(rev, weights=rho2)[rev])
    shared: FloatArray = (1.0 + rho2) * (uu - np.einsum("ij,ij->i", g @ cov, g))
    return shared


def detectable_bias(r: float, delta0: float = DETECTION_DELTA) -> float:
    """The minimal detectable bias (sigma of the row) on a row of redundancy ``r``: the
    bias an outlier test finds with 80 % power (`MIN_REDUNDANCY`); inf at r <= 0."""
    return delta0 / float(np.sqrt(r)) if r > 0.0 else float("inf")


def redundancy_note(r: float, bound: float) -> str:
    """What a refusal says of a row of redundancy ``r`` below ``bound``: that a reflection
    on it goes unseen (any, at r ~ 0; else below its minimal detectable bias)."""
    if r < 1e-6:
        return "redundancy 0: any reflection on it goes unseen"
    return (
        f"redundancy {r:.2g} < {bound:g}: a reflection on it below "
        f"{detectable_bias(r):.3g} sigma goes unseen"
    )


def unchecked_rows(r: FloatArray, bound: float) -> tuple[IntArray, str] | None:
    """The rows (indices into ``r``, their redundancy numbers) below ``bound`` and what a
    refusal says of the weakest (`redundancy_note`); None when every row is checked, and
    always for ``bound <= 0`` (a caller with a check of its own). The one rule of a located
    point's refusal (`locate`) and robust mode's (`all_planes`), which name the rows each
    in its own terms."""
    if bound <= 0.0 or r.size == 0:
        return None
    k = int(np.argmin(r))
    if r[k] >= bound:
        return None
    weak: IntArray = np.flatnonzero(r < bound)
    return weak, redundancy_note(max(float(r[k]), 0.0), bound)


def residuals(planes: PlaneSet, q: FloatArray) -> FloatArray:
    """Signed point-to-plane distances (mm) of the global points ``q`` (one per row)."""
    r: FloatArray = np.einsum("...ij,ij->...i", q, planes.normals) + planes.offsets
    return r


def lever(planes: PlaneSet, q: FloatArray) -> FloatArray:
    """``d r / d theta = t . (q - o)`` per row (mm/rad); negative on the fan side."""
    out: FloatArray = np.einsum("...ij,ij->...i", q - planes.pivots, planes.tangents)
    return out


def sigma_mm(planes: PlaneSet, q: FloatArray) -> FloatArray:
    """A-priori 1-sigma of each residual (mm) at the points ``q``."""
    s: FloatArray = planes.sigma_theta_rad * np.abs(lever(planes, q))
    return s


@dataclass(frozen=True)
class Information:
    """Weighted Jacobian summary at a pose: covariance (contract order) and conditioning."""

    covariance: FloatArray  # (6, 6), contract parametrisation
    condition: float  # of the scaled sqrt-information; inf when singular
    #: (6, 6) inverse of ``Jw^T Jw`` in the Jacobian's own (centred) parametrisation.
    covariance_centred: FloatArray


def information(Jw: FloatArray, lever_arm: FloatArray, radius_mm: float) -> Information:
    """Covariance and conditioning from the sigma-weighted centred Jacobian ``Jw`` (N, 6).

    ``lever_arm`` is ``c - T``: the perturbation centre relative to the object origin.
    Rotation columns are scaled by ``radius_mm`` (the receivers' RMS distance from
    their centroid) so that all six columns are mm of receiver motion; the
    condition number of that scaled matrix's square root is the refusal test's
    measure, inf when its smallest eigenvalue is within 10 eps of zero relative to
    the largest. The covariance is the scaled matrix's inverse from its
    eigen-decomposition, unscaled, then mapped by `contract_covariance`; all of it
    is one compiled call (`_information_kernel`: numpy's dozen calls on 6 x 6 matrices
    cost more than the arithmetic).
    """
    covariance = np.empty((6, 6))
    covariance_centred = np.empty((6, 6))
    cond = information_into(
        Jw, np.asarray(lever_arm, dtype=np.float64), float(radius_mm), covariance,
        covariance_centred,
    )  # fmt: skip
    return Information(covariance, cond, covariance_centred)


def nonlinearity_bound(cov_centred: FloatArray, condition: float, radius_mm: float) -> float:
    """A cheap upper estimate of how much (relative) the covariance may change across its
    own 1-sigma region, from quantities `information` gives: a receiver's 1-sigma motion
    ``s`` (at most the root of the scaled covariance's trace) turns the Jacobian's rotation
    columns by ``s / radius`` and changes the noise levers by less (transmitters are
    farther than the body is wide), and a relative change ``e`` of the Jacobian moves its
    smallest singular value by up to ``e`` times the condition number; the variance by twice
    that. Well-determined poses give ~1e-4: the full check (`all_planes`) is not needed."""
    c = cov_centred
    trace = radius_mm * radius_mm * (c[0, 0] + c[1, 1] + c[2, 2]) + c[3, 3] + c[4, 4] + c[5, 5]
    return 4.0 * condition * float(np.sqrt(max(trace, 0.0))) / radius_mm


#: Linearity check (`linearity_factor`): the fixed point is reached when one more pass
#: raises the factor by less than this ratio, within this many passes.
LINEARITY_SETTLED = 1.05
LINEARITY_ITERATIONS = 8


def linearity_factor(
    cov_centred: FloatArray,
    radius_mm: float,
    covariance_at: Callable[[FloatArray], FloatArray | None],
    limit: float,
) -> float:
    """The smallest factor f >= 1 such that f times ``cov_centred`` (a pose's (w, dt)
    covariance about its centre) bounds the covariance ``covariance_at(d)`` states at
    every point ``d`` 1-sigma (of f times it) along its principal axes: the fixed point
    of "inflate by the worst ratio found on the inflated region's axes"; inf where it
    exceeds ``limit`` on the way, where the covariance is not positive definite, or where
    ``covariance_at`` has none (None). The static solver (`all_planes`) and the
    tracker's update ask it, each re-linearising its own equations at ``d``.

    Why a fixed point and not the ratio at the estimate's own 1-sigma points: where the
    information varies fast, estimates land preferentially where it is large (the
    density of the estimate is that of the angles times 1 / |det J|), so the estimate's
    own region is the stiff one and its neighbours look alike; only the region the
    published covariance claims must be checked against it. Rotations count by the
    receiver motion they cause (``radius_mm``), so the axes are those of receiver motion."""
    scale = np.array([radius_mm] * 3 + [1.0] * 3)
    c0 = cov_centred * np.outer(scale, scale)  # mm of receiver motion everywhere
    lam, V = np.linalg.eigh(c0)
    if not lam[0] > 0.0:
        return float("inf")
    whiten = V / np.sqrt(lam)  # c0^(-1/2) up to a rotation
    axes = V * np.sqrt(lam)  # columns: 1-sigma steps along the principal axes
    factor = 1.0
    for _ in range(LINEARITY_ITERATIONS):
        steps = np.concatenate([axes, -axes], axis=1).T * np.sqrt(factor) / scale
        worst = 1.0
        for d in steps:
            cov2 = covariance_at(d)
            if cov2 is None:
                return float("inf")
            w = whiten.T @ (cov2 * np.outer(scale, scale)) @ whiten
            worst = max(worst, float(np.linalg.eigvalsh(w)[-1]))
        if worst <= factor * LINEARITY_SETTLED:
            return max(factor, worst)
        factor = worst
        if not factor <= limit:
            return float("inf")
    return float("inf")


def condition(info: FloatArray, radius_mm: float) -> float:
    """`information`'s refusal measure alone, from an information block ``Jw^T Jw`` (6, 6)
    (no covariance: its eigenvalues only)."""
    return scaled_condition(np.ascontiguousarray(info, dtype=np.float64), float(radius_mm))


def contract_covariance(cov_centred: FloatArray, lever_arm: FloatArray) -> FloatArray:
    """Map a covariance of (w, dt) about the centre c to the contract's (w, T).

    ``lever_arm = c - T``; first order ``dT = dt + [c - T]x w``, i.e. ``A C A^T`` with
    ``A = [[I, 0], [[c - T]x, I]]``.
    """
    out = np.empty((6, 6))
    contract_into(
        np.ascontiguousarray(cov_centred, dtype=np.float64),
        np.asarray(lever_arm, dtype=np.float64),
        out,
    )
    return out


def rms_radius(points: FloatArray) -> float:
    """RMS distance of points from their centroid (mm): the rotation lever of a body."""
    return float(np.sqrt(np.mean(np.sum((points - points.mean(0)) ** 2, axis=1))))
