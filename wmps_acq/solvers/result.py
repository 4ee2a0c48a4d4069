"""What every solver returns: a pose, a located point, or an explicit refusal.

Conventions (service contract, section 3):

* ``P_glob = R_obj2glob @ P_obj + T_obj2glob_mm`` (seed paper Eq. 8).
* Pose covariance is 6x6 in the order (rotation about global x, y, z in rad as a
  LEFT perturbation ``R <- exp([w]x) R``, then position T in mm). T is kept
  while R turns, so w rotates the body about its own origin (in global axes);
  `std_position_mm` is the marginal 1-sigma of T, the object origin.
* Covariances use the a-priori angular noise (``PlaneSet.sigma_theta_rad``), not
  the a-posteriori variance factor: with 6 to 24 planes that factor is itself too
  noisy to scale by (see docs/solvers.md).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from wmps_acq.geometry import FloatArray, IntArray

_EMPTY_INT: IntArray = np.zeros(0, dtype=np.int64)


@dataclass(frozen=True)
class Insufficient:
    """No answer for this cycle, and why: ``reason`` says what is missing, for a human."""

    method: str
    reason: str


@dataclass(frozen=True)
class PointSolution:
    """One receiver located from its planes (the wMPS location principle), global mm.

    ``plane_rows`` index the input PlaneSet (the rows used; `locate.offset_sensitivity`
    gives the point's response to their offsets).
    """

    position_mm: FloatArray  # (3,)
    covariance_mm2: FloatArray  # (3, 3)
    std_mm: FloatArray  # (3,)
    n_planes: int
    rms_residual_mm: float
    t_s: float
    plane_rows: IntArray


@dataclass(frozen=True)
class PoseSolution:
    """A pose with its uncertainty and the data it was computed from.

    ``plane_rows`` index the input PlaneSet (the rows used); ``residuals_mm`` are
    the signed point-to-plane distances of those rows at the pose. ``outliers`` are
    rows the robust loss rejected (never part of ``plane_rows``). ``chi2`` is the
    sum of squared residuals in units of their a-priori sigma (``n_planes - 6``
    degrees of freedom for the all-planes estimator). ``row_sensitivity`` (6, n_planes),
    a paper method's: the pose's first-order response (the covariance's order) to an
    offset of each used row's residual (mm), what carries a transmitter's calibration
    error into the pose (`calibration_error`); None for a least-squares fit of the
    planes, whose response follows from its rows. ``residual_sigma_mm`` (n_planes,), the
    all-planes fit's: the a-priori 1-sigma of each residual at the pose (what its chi2
    divides by where every row's noise is its own), which the fit diagnostics
    (`TransmitterMisfit`) read; None where the solver did not evaluate it.
    """

    method: str
    R_obj2glob: FloatArray  # (3, 3)
    T_obj2glob_mm: FloatArray  # (3,)
    covariance: FloatArray  # (6, 6)
    std_position_mm: FloatArray  # (3,)
    std_rotation_deg: FloatArray  # (3,)
    residuals_mm: FloatArray  # (n_planes,)
    rms_residual_mm: float
    n_planes: int
    receivers_used: tuple[int, ...]
    plane_rows: IntArray
    t_s: float
    outliers: IntArray = field(default_factory=lambda: _EMPTY_INT.copy())
    chi2: float = float("nan")
    iterations: int = 0
    row_sensitivity: FloatArray | None = None
    residual_sigma_mm: FloatArray | None = None


@dataclass(frozen=True)
class UncheckedPose(Insufficient):
    """A pose its rows fit that robust mode will not stand by: a row that no other row
    checks (redundancy below `model.MIN_REDUNDANCY`), so a reflection on it would pass
    every test. Published by no one as it is; ``solution`` is for a caller that checks it
    otherwise: a track's (re)start, whose prediction the next cycles' crossings must
    confirm before anything is published (without it a still body seen by four receivers,
    one transmitter each, could never start a track)."""

    solution: PoseSolution


def receivers_of(receiver_rows: IntArray) -> tuple[int, ...]:
    """The distinct receiver indices of some plane rows, ascending."""
    return tuple(np.unique(receiver_rows).tolist())


def make_pose(
    method: str,
    R: FloatArray,
    T: FloatArray,
    covariance: FloatArray,
    residuals_mm: FloatArray,
    receivers_used: tuple[int, ...],
    rows: IntArray,
    t_s: float,
    *,
    outliers: IntArray | None = None,
    chi2: float = float("nan"),
    iterations: int = 0,
    row_sensitivity: FloatArray | None = None,
    residual_sigma_mm: FloatArray | None = None,
) -> PoseSolution:
    """Assemble a PoseSolution, deriving the 1-sigma values and the RMS residual."""
    rms = float(np.sqrt(residuals_mm @ residuals_mm / residuals_mm.size)) if rows.size else 0.0
    std = np.sqrt(np.maximum(covariance.diagonal(), 0.0))
    return PoseSolution(
        method=method,
        R_obj2glob=R,
        T_obj2glob_mm=T,
        covariance=covariance,
        std_position_mm=std[3:],
        std_rotation_deg=np.degrees(std[:3]),
        residuals_mm=residuals_mm,
        rms_residual_mm=rms,
        n_planes=int(rows.size),
        receivers_used=receivers_used,
        plane_rows=rows,
        t_s=t_s,
        outliers=_EMPTY_INT.copy() if outliers is None else outliers,
        chi2=chi2,
        iterations=iterations,
        row_sensitivity=row_sensitivity,
        residual_sigma_mm=residual_sigma_mm,
    )
