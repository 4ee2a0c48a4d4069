"""The a-posteriori variance factor of an object's static fits, over many cycles, and
each transmitter's share of their misfit.

One fit's chi2 says little about the noise model (18 degrees of freedom: +-33 %
relative 1-sigma); a hundred fits' say whether the configured ``sigma_theta``,
the period jitter and the transmitters' calibration fit the data. A steady
calibration error does not show in one fit's consistency test (the fit absorbs
most of it) but raises every fit's chi2 a little: the factor is where it shows, and
the transmitters' shares say which transmitter it comes from.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from wmps_acq.geometry import FloatArray, PlaneSet
from wmps_acq.solvers import PoseSolution
from wmps_acq.solvers.model import sigma_mm

#: Static fits the variance factor remembers: each new fit weighs 1 / this (an
#: exponentially weighted mean over about the last 100 fits).
VARIANCE_FACTOR_MEMORY = 100.0
_KEEP = 1.0 - 1.0 / VARIANCE_FACTOR_MEMORY  # the weight left to the sums before a fit
#: Weighted degrees of freedom before the factor is reported: its relative 1-sigma is
#: sqrt(2 / dof), 10 % here (a dozen fits of 24 planes).
VARIANCE_FACTOR_MIN_DOF = 200.0


@dataclass
class VarianceFactor:
    """One object's static all-planes fits: their chi2 and degrees of freedom
    (``n_planes - 6``), each an exponentially weighted sum; the factor is their ratio."""

    chi2: float = 0.0
    dof: float = 0.0

    def add(self, solution: PoseSolution) -> float | None:
        """Take one fit; the factor once enough degrees of freedom are behind it."""
        dof = solution.n_planes - 6
        if dof > 0:
            self.chi2 = _KEEP * self.chi2 + solution.chi2
            self.dof = _KEEP * self.dof + dof
        return self.chi2 / self.dof if self.dof >= VARIANCE_FACTOR_MIN_DOF else None


@dataclass
class TransmitterMisfit:
    """Every transmitter's share of the static fits' misfit: per transmitter, the squared
    residuals of its rows in units of their a-priori sigma (each fit's scaled by
    ``n / (n - 6)``, so that a row expects 1 on average) and its row count, exponentially
    weighted over about the last `VARIANCE_FACTOR_MEMORY` fits it took part in.

    A transmitter whose calibration moved leaves its rows fitting worse than the
    others' (the fit spreads the error, but the moved transmitter keeps most of it):
    in the four-transmitter cell, one moved by 1 mm gave 7.4 against 1.1-2.5.
    """

    squares: dict[int, float] = field(default_factory=dict)
    rows: dict[int, float] = field(default_factory=dict)

    def add(self, planes: PlaneSet, receivers_obj_mm: FloatArray, solution: PoseSolution) -> None:
        """Take one static fit of ``planes`` (its rows: ``solution.plane_rows``, whose
        residuals it holds, and their sigmas where the fit gives them:
        ``solution.residual_sigma_mm``, else evaluated at the pose here); per static cycle,
        so a few vector operations."""
        rows = solution.plane_rows
        n = rows.size
        if n <= 6:
            return
        sigma = solution.residual_sigma_mm
        if sigma is None:
            at = receivers_obj_mm @ solution.R_obj2glob.T + solution.T_obj2glob_mm
            sigma = sigma_mm(planes.select(rows), at[planes.receiver[rows]])
        z = solution.residuals_mm / sigma
        if not np.isfinite(z).all():  # a row without noise: nothing to weigh it by
            return
        tx = planes.transmitter[rows]
        squares = np.bincount(tx, weights=z * z) * (n / (n - 6))
        counts = np.bincount(tx)
        for t in np.flatnonzero(counts).tolist():
            self.squares[t] = _KEEP * self.squares.get(t, 0.0) + float(squares[t])
            self.rows[t] = _KEEP * self.rows.get(t, 0.0) + float(counts[t])


def transmitter_factors(squares: dict[int, float], rows: dict[int, float]) -> dict[int, float]:
    """Each transmitter's mean squared normalised residual (`TransmitterMisfit`), for those
    with `VARIANCE_FACTOR_MIN_DOF` weighted rows behind it (1: its rows fit as the noise
    model says)."""
    return {tx: squares[tx] / n for tx, n in sorted(rows.items()) if n >= VARIANCE_FACTOR_MIN_DOF}
