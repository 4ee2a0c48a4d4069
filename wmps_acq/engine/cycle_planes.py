"""From an assembled measurement cycle to the plane equations the solvers take.

One SWEEP row carries up to two crossings (plane 1, plane 2). Each valid one
becomes a `PlaneSet` row: scan angle from ``dt / period`` (WSP/1 section 1;
the nominal speed when the period is unknown), global plane from the
transmitter's calibration, crossing time ``t_sync + dt`` on the object's
reference clock, and the angular noise of the crossing.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

from wmps_acq.engine._planes_kernel import crossing_planes
from wmps_acq.geometry import FloatArray, IntArray, PlaneSet, TransmitterArray
from wmps_acq.revolution_noise import RevolutionJitter

#: A crossing flagged weak by the processor is kept, with its noise inflated by this factor:
#: a weak pulse has a flatter edge, so its timing is worse, but it is not wrong.
WEAK_SIGNAL_NOISE_FACTOR = 3.0
#: Strobes of one transmitter closer than this (s) are one revolution: the same strobe seen
#: through two processors' aligned clocks differs by microseconds, two revolutions of a
#: transmitter (below 500 rev/s) by more than 2 ms.
SAME_REVOLUTION_S = 1e-3


class CycleObservations(Protocol):
    """What `planes_from_cycle` reads of an assembled cycle (one row per sweep)."""

    @property
    def receiver(self) -> IntArray: ...
    @property
    def transmitter(self) -> IntArray: ...
    @property
    def t_sync_s(self) -> FloatArray: ...
    @property
    def dt1_s(self) -> FloatArray: ...
    @property
    def dt2_s(self) -> FloatArray: ...
    @property
    def period_s(self) -> FloatArray: ...
    @property
    def valid1(self) -> NDArray[np.bool_]: ...
    @property
    def valid2(self) -> NDArray[np.bool_]: ...
    @property
    def weak(self) -> NDArray[np.bool_]: ...
    @property
    def period_change_rms(self) -> FloatArray: ...


@dataclass(frozen=True)
class PlaneDiscards:
    """Crossings of a cycle that could not become planes, by reason."""

    unknown_transmitter: int = 0
    invalid_angle: int = 0


def planes_from_cycle(
    cycle: CycleObservations,
    transmitters: TransmitterArray,
    sigma_theta_rad: float,
    period_jitter: float | None = 0.0,
) -> tuple[PlaneSet, PlaneDiscards]:
    """Global planes of every valid crossing of ``cycle``.

    ``sigma_theta_rad`` is the angular noise of one crossing. ``period_jitter``
    (relative, 1-sigma) is the revolution-to-revolution jitter of a
    transmitter's period: the scan angle divides by the period of the previous
    revolution, so a crossing at angle theta errs by about ``sqrt(2) *
    period_jitter * theta`` more, which is added to its noise; None takes the
    assembler's measurement of each transmitter instead (``period_change_rms``,
    the RMS of the relative period change, which is that ``sqrt(2) *
    period_jitter``; while a transmitter's measurement is young, never less than
    it may be: `RevolutionTracker` gives the posterior mean, and the ceiling of
    what counts as jitter before a few changes). That error is
    the same relative one for every crossing of the revolution, so the planes
    say which part of their noise each revolution shares (``PlaneSet.jitter``)
    and the estimators weigh them as correlated (`revolution_noise`).
    Consecutive revolutions of a transmitter share the period between them, so
    their errors are anti-correlated (-1/2); that is left out: a cycle holds
    two revolutions of a transmitter only when it spins faster than the
    reference, and across cycles the tracker's fusion only becomes conservative.

    Crossings from a transmitter id that is not calibrated, and crossings whose
    scan angle is invalid (a delay of a full period or more, or an unknown
    period without a nominal speed), are dropped and counted in the returned
    `PlaneDiscards`; the rest are unaffected.
    """
    n = 2 * cycle.receiver.shape[0]  # room for both crossings of every sweep
    normals, tangents, pivots = np.empty((n, 3)), np.empty((n, 3)), np.empty((n, 3))
    receiver, tx_row, plane, revolution = np.empty((4, n), dtype=np.int64)
    offsets, time_s, sigma, shared, own = np.empty((5, n))
    # The dtypes the compiled loop reads: np.asarray returns an assembled cycle's arrays
    # as they are, and converts a caller's own (float32, int32).
    f64 = np.float64
    m, n_unknown, n_invalid, any_shared = crossing_planes(
        transmitters.indices_of(cycle.transmitter), np.asarray(cycle.receiver, np.int64),
        np.asarray(cycle.t_sync_s, f64), np.asarray(cycle.dt1_s, f64),
        np.asarray(cycle.dt2_s, f64), np.asarray(cycle.period_s, f64),
        _flags(cycle.valid1), _flags(cycle.valid2), _flags(cycle.weak),
        np.asarray(cycle.period_change_rms, f64),
        transmitters.normals_tx, transmitters.offsets_tx, transmitters.R_tx2glob,
        transmitters.T_tx2glob_mm, transmitters.omega_nominal_rad_s,
        sigma_theta_rad, WEAK_SIGNAL_NOISE_FACTOR,
        0.0 if period_jitter is None else math.sqrt(2.0) * period_jitter,
        period_jitter is None, SAME_REVOLUTION_S,
        normals, offsets, tangents, pivots, receiver, tx_row, plane, time_s, sigma, shared, own,
        revolution,
    )  # fmt: skip
    planes = PlaneSet(
        normals=normals[:m],
        offsets=offsets[:m],
        tangents=tangents[:m],
        pivots=pivots[:m],
        receiver=receiver[:m],
        transmitter=transmitters.ids[tx_row[:m]],
        plane=plane[:m],
        time_s=time_s[:m],
        sigma_theta_rad=sigma[:m],
        jitter=RevolutionJitter(revolution[:m], shared[:m], own[:m]) if any_shared else None,
    )
    return planes, PlaneDiscards(unknown_transmitter=n_unknown, invalid_angle=n_invalid)


def _flags(values: NDArray[np.bool_]) -> NDArray[np.uint8]:
    """A boolean array as the bytes the compiled loop reads (a view where it can be)."""
    return values.view(np.uint8) if values.dtype == np.bool_ else values.astype(np.uint8)
