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

The same test serves a single receiver's static fixes (``rotation=False``,
`point_track`): positions and their 3x3 covariances, 3 dof.
"""

from __future__ import annotations

import numpy as np

from wmps_acq.geometry import FloatArray
from wmps_acq.solvers.model import chi2_gate
from wmps_acq.tracking._motion_kernel import shift_chi2
from wmps_acq.tracking.state import log_so3


class StillnessTest:
    """Sliding window of poses ``(R, x, cov)`` (`add`), or with ``rotation=False`` of
    points ``(x, cov)`` (`add_point`); each answers "still?".

    The window is kept in two arrays, oldest first (a full window shifts by one), so
    a test reads slices of them instead of stacking the poses anew every cycle. They
    hold 6-vectors (rotation, position) for points too, for the compiled `shift_chi2`:
    a point's rotation part is zero with a unit covariance uncoupled from its position,
    which its elimination solves to zero exactly, so the chi-square is the position's
    alone, and the gate has 3 dof.
    """

    def __init__(self, cycles: int, alpha: float, *, rotation: bool = True) -> None:
        self.cycles = cycles
        self.rotation = rotation
        self.gate = chi2_gate(6 if rotation else 3, alpha)
        self._errors = np.zeros((cycles, 6))
        self._covs = np.zeros((cycles, 6, 6))
        if not rotation:
            self._covs[:, :3, :3] = np.eye(3)
        self._n = 0
        self._R0: FloatArray | None = None
        self._x0: FloatArray | None = None
        self.presumed = False

    def reset(self, *, presumed: bool = False) -> None:
        """Forget every pose (after a manoeuvre, a gap, a restart)."""
        self._n = 0
        self._R0 = self._x0 = None
        self.presumed = presumed

    def add(self, R: FloatArray, x_mm: FloatArray, cov: FloatArray) -> bool:
        """Add a pose (rotation, reference point, 6x6 covariance in that order); still?"""
        assert self.rotation
        if self._R0 is None:
            self._R0 = R
        n = self._slot(x_mm)
        self._errors[n, :3] = log_so3(R @ self._R0.T)
        self._covs[n] = cov
        return self._test(n + 1)

    def add_point(self, x_mm: FloatArray, cov: FloatArray) -> bool:
        """Add a point (position, 3x3 covariance) to a test without rotation; still?"""
        assert not self.rotation
        n = self._slot(x_mm)
        self._covs[n, 3:, 3:] = cov
        return self._test(n + 1)

    def _slot(self, x_mm: FloatArray) -> int:
        """The row the new entry takes (the oldest leaves a full window), its position
        error from the window's reference (the first position since the reset) written."""
        if self._x0 is None:
            self._x0 = x_mm
        n = self._n
        if n == self.cycles:  # full: the oldest leaves
            self._errors[:-1] = self._errors[1:]
            self._covs[:-1] = self._covs[1:]
            n -= 1
        self._errors[n, 3:] = x_mm - self._x0
        return n

    def _test(self, n: int) -> bool:
        """The window's verdict with ``n`` entries (module docstring)."""
        self._n = n
        if n < (2 if self.presumed else self.cycles):
            return False
        e, c = self._errors[:n], self._covs[:n]
        still = shift_chi2(e, c, n - 1) <= self.gate and (
            n < 4 or shift_chi2(e, c, n // 2) <= self.gate
        )
        self.presumed &= still
        return still
