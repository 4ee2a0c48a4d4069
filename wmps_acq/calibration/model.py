"""The calibration problem as plain arrays: intrinsics, plane crossings, bar, control points.

A scale-bar session reduces to *points* (one per bar end per bar position, plus
one per static control receiver), each crossed by some transmitters' laser
planes at measured scan angles. Everything downstream (initialisation, bundle
adjustment, report) reads these containers; none of them does I/O.

Frames and units: transmitter frames as in `wmps_acq.geometry`; the *gauge
frame* is the reference transmitter's frame (no control points) or the global
frame of the control points. Lengths in mm, angles in radians.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from wmps_acq.errors import CalibrationError
from wmps_acq.geometry import FloatArray, IntArray, Transmitter, TransmitterArray, unit_normal

#: Receivers are defined by ``(processor, channel)`` everywhere in wmps-acq.
ReceiverKey = tuple[int, int]


@dataclass(frozen=True)
class Intrinsics:
    """The intrinsics of K transmitters, stacked (rows are the transmitters' order).

    ``normals[k, p]`` is the unit normal of plane p+1 at the initial time and
    ``delta_d_mm[k]`` the plane-2 offset along the spin axis (seed paper Eq. 3).
    """

    ids: IntArray
    normals: FloatArray
    delta_d_mm: FloatArray
    offsets: FloatArray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        if self.normals.shape != (len(self.ids), 2, 3) or self.delta_d_mm.shape != self.ids.shape:
            raise CalibrationError("intrinsics arrays do not describe the same transmitters")
        if len(set(self.ids.tolist())) != len(self.ids):
            raise CalibrationError(f"duplicate transmitter ids in {self.ids.tolist()}")
        object.__setattr__(self, "offsets", plane_offsets(self.normals, self.delta_d_mm))

    @classmethod
    def from_values(
        cls,
        ids: Sequence[int],
        n1: Sequence[FloatArray],
        n2: Sequence[FloatArray],
        delta_d_mm: Sequence[float],
    ) -> Intrinsics:
        """Intrinsics from per-transmitter values; normals are normalised, never re-oriented."""
        if not len(ids) == len(n1) == len(n2) == len(delta_d_mm):
            raise CalibrationError("intrinsics need one n1, n2 and delta_d per transmitter id")
        normals = np.array([[unit_normal(a), unit_normal(b)] for a, b in zip(n1, n2, strict=True)])
        return cls(
            np.asarray(ids, dtype=np.int64),
            normals.reshape(len(ids), 2, 3),
            np.asarray(delta_d_mm, dtype=np.float64),
        )

    def __len__(self) -> int:
        return len(self.ids)

    def with_extrinsics(
        self,
        R: FloatArray,
        T: FloatArray,
        covariance: FloatArray | None = None,
        held: Sequence[FloatArray | None] = (),
        response: FloatArray | None = None,
    ) -> TransmitterArray:
        """These transmitters placed at (R, T) (K, 3, 3), (K, 3), as the service would use
        them; ``covariance`` (6K x 6K) their extrinsics' joint one, in this order, or (10K x
        10K) with their intrinsics' (`BundleResult.calibration_covariance`); ``held`` each
        one's intrinsics' stated covariance (None, or none given: not stated) and
        ``response`` (6K x 4K) how the extrinsics absorbed their errors
        (`BundleResult.intrinsic_response`)."""
        parameters = 6 if covariance is None else len(covariance) // len(self)
        stated = list(held) or [None] * len(self)
        ids = self.ids.tolist()
        return TransmitterArray(
            [
                Transmitter(int(self.ids[k]), self.normals[k, 0], self.normals[k, 1],
                            float(self.delta_d_mm[k]), R[k], T[k],
                            intrinsic_covariance=stated[k])
                for k in range(len(self))
            ],
            None if covariance is None else (ids, covariance),
            parameters,
            None if response is None else (ids, response),
        )  # fmt: skip

    def index_of(self, transmitter_id: int) -> int:
        """Row of a transmitter id; `CalibrationError` for an unknown one."""
        rows = np.flatnonzero(self.ids == transmitter_id)
        if rows.size == 0:
            raise CalibrationError(
                f"transmitter {transmitter_id} is not configured (known: {self.ids.tolist()})"
            )
        return int(rows[0])


def plane_offsets(normals: FloatArray, delta_d_mm: FloatArray) -> FloatArray:
    """Offsets d_1 = 0 and d_2 = n_2z * delta_d of stacked intrinsics, shape (K, 2)."""
    return np.stack([np.zeros_like(delta_d_mm), normals[:, 1, 2] * delta_d_mm], -1)


@dataclass(frozen=True)
class Crossings:
    """Plane crossings, one row each: point ``point[i]`` lies on plane ``plane[i]`` (0/1)
    of transmitter row ``transmitter[i]`` at scan angle ``theta[i]`` (rad, 1-sigma
    ``sigma_theta[i]``)."""

    point: IntArray
    transmitter: IntArray
    plane: IntArray
    theta: FloatArray
    sigma_theta: FloatArray

    def __len__(self) -> int:
        return len(self.point)

    def select(self, mask: NDArray[np.bool_] | IntArray) -> Crossings:
        """The rows selected by a boolean mask or an index array."""
        return Crossings(
            self.point[mask],
            self.transmitter[mask],
            self.plane[mask],
            self.theta[mask],
            self.sigma_theta[mask],
        )


@dataclass(frozen=True)
class ControlPoints:
    """Points with known gauge-frame coordinates (mm) and their 1-sigma (mm)."""

    point: IntArray
    xyz_mm: FloatArray
    sigma_mm: FloatArray

    def __len__(self) -> int:
        return len(self.point)


@dataclass(frozen=True)
class CalibrationProblem:
    """Everything the estimator needs.

    ``bar_a[j], bar_b[j]`` are the points of the two bar ends at bar position j,
    ``bar_length_mm`` their calibrated distance and ``bar_sigma_mm`` the 1-sigma
    of one position's length (receiver centring, bar flexing), independent from
    position to position; ``bar_length_std_mm`` the 1-sigma of ``bar_length_mm`` itself
    (its certificate), the one error every position shares. ``reference``
    is the row of the reference transmitter; with ``control`` given the gauge is
    the control points' frame instead.
    """

    intrinsics: Intrinsics
    crossings: Crossings
    n_points: int
    bar_a: IntArray
    bar_b: IntArray
    bar_length_mm: float
    bar_sigma_mm: float
    reference: int
    control: ControlPoints | None = None
    bar_length_std_mm: float = 0.0

    def __post_init__(self) -> None:
        if not self.bar_length_mm > 0.0 or not self.bar_sigma_mm > 0.0:
            raise CalibrationError("the bar length and its sigma must be positive")
        if not 0.0 <= self.bar_length_std_mm < np.inf:
            raise CalibrationError("the bar length's 1-sigma must be finite and >= 0")
        if not 0 <= self.reference < len(self.intrinsics):
            raise CalibrationError(f"reference transmitter row {self.reference} out of range")
        c = self.crossings
        if len(c) and (c.point.max() >= self.n_points or c.point.min() < 0):
            raise CalibrationError("a crossing refers to a point that does not exist")
        if len(c) and (c.transmitter.min() < 0 or c.transmitter.max() >= len(self.intrinsics)):
            raise CalibrationError("a crossing refers to a transmitter that is not configured")
        if not (np.all(np.isin(c.plane, (0, 1))) and np.all(np.isfinite(c.theta))
                and np.all(c.sigma_theta > 0)):
            raise CalibrationError("crossings need plane 0 or 1, a finite angle, sigma > 0")
        if self.bar_a.shape != self.bar_b.shape:
            raise CalibrationError("every bar position needs both ends")
