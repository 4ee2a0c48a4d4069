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
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.stats import chi2 as chi2_dist

from wmps_acq.geometry import FloatArray, PlaneSet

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
#: Machine epsilon, looked up once (np.finfo is a call on every use).
_EPS = float(np.finfo(float).eps)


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
    condition number of that scaled matrix is the refusal test's measure.
    """
    scale2 = _scale_outer(radius_mm)
    H = (Jw.T @ Jw) / scale2
    lam, V = np.linalg.eigh(H)
    cond = _condition_of(lam)
    if cond == float("inf"):
        inf = np.full((6, 6), np.inf)
        return Information(inf, cond, inf)
    cov_c = ((V / lam) @ V.T) / scale2
    return Information(contract_covariance(cov_c, lever_arm), cond, cov_c)


def condition(info: FloatArray, radius_mm: float) -> float:
    """`information`'s refusal measure alone, from an information block ``Jw^T Jw`` (6, 6)
    (no covariance: its eigenvalues only)."""
    return _condition_of(np.linalg.eigvalsh(info / _scale_outer(radius_mm)))


def _condition_of(lam: NDArray[np.floating[Any]]) -> float:
    """Condition number of the scaled sqrt-information from its ascending eigenvalues
    ``lam``; inf when it is singular to rounding."""
    lam_max = float(lam[-1])
    if not lam_max > 0.0 or lam[0] <= lam_max * _EPS * 10:
        return float("inf")
    return float(np.sqrt(lam_max / lam[0]))


@lru_cache(maxsize=64)
def _scale_outer(radius_mm: float) -> FloatArray:
    scale = np.array([radius_mm] * 3 + [1.0] * 3)
    out: FloatArray = np.outer(scale, scale)
    out.flags.writeable = False
    return out


def contract_covariance(cov_centred: FloatArray, lever_arm: FloatArray) -> FloatArray:
    """Map a covariance of (w, dt) about the centre c to the contract's (w, T).

    ``lever_arm = c - T``; first order ``dT = dt + [c - T]x w``.
    """
    x, y, z = lever_arm.tolist()
    A = np.array([
        [1.0, 0.0, 0.0, 0.0, 0.0, 0.0],
        [0.0, 1.0, 0.0, 0.0, 0.0, 0.0],
        [0.0, 0.0, 1.0, 0.0, 0.0, 0.0],
        [0.0, -z, y, 1.0, 0.0, 0.0],
        [z, 0.0, -x, 0.0, 1.0, 0.0],
        [-y, x, 0.0, 0.0, 0.0, 1.0],
    ])  # fmt: skip
    out: FloatArray = A @ cov_centred @ A.T
    return out


def rms_radius(points: FloatArray) -> float:
    """RMS distance of points from their centroid (mm): the rotation lever of a body."""
    return float(np.sqrt(np.mean(np.sum((points - points.mean(0)) ** 2, axis=1))))
