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

from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from scipy.stats import chi2 as chi2_dist

from wmps_acq.geometry import FloatArray, PlaneSet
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


@lru_cache(maxsize=256)
def chi2_gate(dof: int, alpha: float = CHI2_ALPHA) -> float:
    """Largest chi2 consistent with the noise model at false-alarm rate ``alpha``."""
    return float(chi2_dist.isf(alpha, dof)) if dof > 0 else MINIMAL_GATE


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
