"""Is a tracked body standing still? A test on its recent poses (pure maths).

A still body is best measured by the static solver (no motion states to
estimate), but a body that moves slowly blurs a static solve by ~6 um per
mm/s on the seed paper's setup. The test keeps the last ``cycles`` poses of
the track (as error vectors from a fixed reference pose, with their 6x6
covariances) and asks two chi-square questions (6 dof, false alarm ``alpha``
each, cycles taken as independent):

* has the mean pose of the newer half of the window moved from the older half?
  A body moving at v shifts them by ~v * window / 2: over 10 cycles at 30 Hz
  about 0.6 mm/s is detected (alpha 1e-5), where the static blur is ~0.1 sigma;
* has the newest pose moved from the mean of the others? This catches a start
  within a cycle or two.

A window that was opened *presumed still* (the track started on a static fit
consistent with the noise) answers from two poses on; otherwise it must be
full first. Any "moving" answer ends the presumption.
"""

from __future__ import annotations

import numpy as np

from wmps_acq.geometry import FloatArray
from wmps_acq.solvers.model import chi2_gate
from wmps_acq.tracking._motion_kernel import shift_chi2
from wmps_acq.tracking.state import log_so3


class StillnessTest:
    """Sliding window of poses ``(R, x, cov)``; `add` answers "still?" after each.

    The window is kept in two arrays, oldest first (a full window shifts by one), so
    a test reads slices of them instead of stacking the poses anew every cycle.
    """

    def __init__(self, cycles: int, alpha: float) -> None:
        self.cycles = cycles
        self.gate = chi2_gate(6, alpha)
        self._errors = np.empty((cycles, 6))
        self._covs = np.empty((cycles, 6, 6))
        self._n = 0
        self._reference: tuple[FloatArray, FloatArray] | None = None
        self.presumed = False

    def reset(self, *, presumed: bool = False) -> None:
        """Forget every pose (after a manoeuvre, a gap, a restart)."""
        self._n = 0
        self._reference = None
        self.presumed = presumed

    def add(self, R: FloatArray, x_mm: FloatArray, cov: FloatArray) -> bool:
        """Add a pose (rotation, reference point, 6x6 covariance in that order); still?"""
        if self._reference is None:
            self._reference = (R, x_mm)
        R0, x0 = self._reference
        n = self._n
        if n == self.cycles:  # full: the oldest leaves
            self._errors[:-1] = self._errors[1:]
            self._covs[:-1] = self._covs[1:]
            n -= 1
        self._errors[n, :3] = log_so3(R @ R0.T)
        self._errors[n, 3:] = x_mm - x0
        self._covs[n] = cov
        self._n = n = n + 1
        if n < (2 if self.presumed else self.cycles):
            return False
        e, c = self._errors[:n], self._covs[:n]
        still = shift_chi2(e, c, n - 1) <= self.gate and (
            n < 4 or shift_chi2(e, c, n // 2) <= self.gate
        )
        self.presumed &= still
        return still
