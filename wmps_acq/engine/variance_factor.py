"""The a-posteriori variance factor of an object's static fits, over many cycles.

One fit's chi2 says little about the noise model (18 degrees of freedom: +-33 %
relative 1-sigma); a hundred fits' say whether the configured ``sigma_theta``,
the period jitter and the transmitters' calibration fit the data. A steady
calibration error does not show in one fit's consistency test (the fit absorbs
most of it) but raises every fit's chi2 a little: the factor is where it shows.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from wmps_acq.solvers import PoseSolution

#: Static fits the variance factor remembers: each new fit weighs 1 / this (an
#: exponentially weighted mean over about the last 100 fits).
VARIANCE_FACTOR_MEMORY = 100.0
#: Weighted degrees of freedom before the factor is reported: its relative 1-sigma is
#: sqrt(2 / dof), 10 % here (a dozen fits of 24 planes).
VARIANCE_FACTOR_MIN_DOF = 200.0


@dataclass
class VarianceFactor:
    """One object's static fits: their chi2 and degrees of freedom (``n_planes - 6``),
    each an exponentially weighted sum; the factor is their ratio."""

    chi2: float = 0.0
    dof: float = 0.0

    def add(self, solution: PoseSolution) -> float | None:
        """Take one fit; the factor once enough degrees of freedom are behind it."""
        dof = solution.n_planes - 6
        if dof > 0 and math.isfinite(solution.chi2):
            keep = 1.0 - 1.0 / VARIANCE_FACTOR_MEMORY
            self.chi2 = keep * self.chi2 + solution.chi2
            self.dof = keep * self.dof + dof
        return self.chi2 / self.dof if self.dof >= VARIANCE_FACTOR_MIN_DOF else None
