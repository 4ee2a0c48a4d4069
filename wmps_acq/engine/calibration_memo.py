"""A still body's calibration covariance, computed once while it stays put.

A pose's sensitivity to the transmitters' calibration depends on the rows it used
and, smoothly, on where the body is: moving the receivers by 1 mm at ~4 m from the
transmitters changes it by about 1 / 4000 of itself. A still body (a part on a jig,
for hours) has the same rows and nearly the same pose every cycle, so its
calibration covariance is reused while both hold: the same rows (receiver,
transmitter, fan and revolution of each) and every receiver within `REUSE_MM` of
where it was computed. The rows of a still body take a few patterns (a faster
transmitter gives one revolution to a cycle, then two), so the latest `PATTERNS`
are kept. Cost while reused: ~20 us a cycle against 115-250 us on the same host
(docs/performance.md).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from wmps_acq.geometry import FloatArray, PlaneSet, TransmitterArray
from wmps_acq.solvers import PoseSolution
from wmps_acq.solvers.calibration_error import pose_calibration_covariance

#: Receivers moved by less than this (mm) since the covariance was computed reuse it: the
#: sensitivity changes by ~REUSE_MM / range (2.5e-4 at 4 m), far below what a 1-sigma says.
REUSE_MM = 1.0
#: Row patterns remembered per object (the oldest is forgotten first).
PATTERNS = 8


@dataclass(frozen=True)
class _Computed:
    receivers_glob_mm: FloatArray  # the body's receivers where it was computed
    covariance: FloatArray


class CalibrationMemo:
    """One object's latest calibration covariances, by the rows they were computed from,
    and where its receivers were then."""

    def __init__(self, transmitters: TransmitterArray, receivers_obj_mm: FloatArray) -> None:
        self.transmitters = transmitters
        self.receivers_obj_mm = receivers_obj_mm
        self._computed: dict[bytes, _Computed] = {}  # by rows, oldest first
        #: Poses whose covariance was computed, not reused (for the tests and the docs).
        self.computed = 0

    def covariance(self, planes: PlaneSet, pose: PoseSolution) -> FloatArray | None:
        """`pose_calibration_covariance` of ``pose``, reused where it still holds."""
        rows = _identity(planes, pose)
        at = self.receivers_obj_mm @ pose.R_obj2glob.T + pose.T_obj2glob_mm
        known = self._computed.get(rows)
        if known is not None and float(np.max(np.abs(at - known.receivers_glob_mm))) <= REUSE_MM:
            return known.covariance
        self.computed += 1
        covariance = pose_calibration_covariance(
            planes, self.receivers_obj_mm, pose, self.transmitters
        )
        if covariance is not None:
            self._computed.pop(rows, None)
            if len(self._computed) >= PATTERNS:
                del self._computed[next(iter(self._computed))]
            self._computed[rows] = _Computed(at, covariance)
        return covariance


def _identity(planes: PlaneSet, pose: PoseSolution) -> bytes:
    """Which crossings a pose used: receiver, transmitter, fan and (where the noise is
    shared) revolution of each of its rows, in order."""
    used = pose.plane_rows
    parts = [planes.receiver[used], planes.transmitter[used], planes.plane[used]]
    if planes.jitter is not None:
        parts.append(planes.jitter.revolution[used])
    return np.concatenate(parts).tobytes()
