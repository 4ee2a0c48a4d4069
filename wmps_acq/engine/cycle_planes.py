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

from wmps_acq.geometry import FloatArray, IntArray, PlaneSet, TransmitterArray, scan_angle
from wmps_acq.revolution_noise import RevolutionJitter

#: A crossing flagged weak by the processor is kept, with its noise inflated by this factor:
#: a weak pulse has a flatter edge, so its timing is worse, but it is not wrong.
WEAK_SIGNAL_NOISE_FACTOR = 3.0
#: Strobes of one transmitter closer than this (s) are one revolution: the same strobe seen
#: through two processors' aligned clocks differs by microseconds, two revolutions of a
#: transmitter (below 500 rev/s) by more than 2 ms.
SAME_REVOLUTION_S = 1e-3
#: Transmitters' strobe times are told apart in one sort by offsetting them this much (s)
#: per transmitter row; a cycle's strobes span far less.
_TX_KEY_S = 1e6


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
    period_jitter``; 0 while a transmitter is not measured yet). That error is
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
    tx_row = transmitters.indices_of(cycle.transmitter)
    known = tx_row >= 0
    # Candidate crossings, plane 1 rows first, then plane 2 rows, each in sweep order.
    i1, i2 = (cycle.valid1 & known).nonzero()[0], (cycle.valid2 & known).nonzero()[0]
    n_unknown = (
        int(np.count_nonzero(cycle.valid1)) + int(np.count_nonzero(cycle.valid2))
        - i1.size - i2.size
    )  # fmt: skip
    sweep = np.concatenate([i1, i2])
    plane = np.zeros(sweep.size, dtype=np.int64)
    plane[i1.size :] = 1
    dt_s = np.concatenate([cycle.dt1_s[i1], cycle.dt2_s[i2]])
    rows = tx_row[sweep]
    theta = scan_angle(dt_s, cycle.period_s[sweep], 1.0, transmitters.omega_nominal_rad_s[rows])
    usable = np.isfinite(theta)
    n_invalid = int(usable.size - np.count_nonzero(usable))
    if n_invalid:
        sweep, plane, rows = sweep[usable], plane[usable], rows[usable]
        dt_s, theta = dt_s[usable], theta[usable]
    normals, offsets, tangents, pivots = transmitters.planes(rows, plane, theta)
    weak = cycle.weak[sweep]
    own = np.where(weak, WEAK_SIGNAL_NOISE_FACTOR, 1.0) * sigma_theta_rad
    if period_jitter is None:
        shared = cycle.period_change_rms[sweep] * theta
        any_shared = bool(shared.any())
    else:
        shared = math.sqrt(2.0) * period_jitter * theta
        any_shared = period_jitter > 0.0
    jitter = None
    if any_shared and sweep.size:
        jitter = RevolutionJitter(_revolutions(rows, cycle.t_sync_s[sweep]), shared, own)
    planes = PlaneSet(
        normals=normals,
        offsets=offsets,
        tangents=tangents,
        pivots=pivots,
        receiver=cycle.receiver[sweep].astype(np.int64),
        transmitter=transmitters.ids[rows],
        plane=plane + 1,
        time_s=cycle.t_sync_s[sweep] + dt_s,
        sigma_theta_rad=np.hypot(own, shared),
        jitter=jitter,
    )
    return planes, PlaneDiscards(unknown_transmitter=n_unknown, invalid_angle=n_invalid)


def _revolutions(tx_rows: IntArray, t_sync_s: FloatArray) -> IntArray:
    """Dense labels of the transmitter revolutions of some crossings: the same transmitter
    and strobes within `SAME_REVOLUTION_S` of each other."""
    key = tx_rows * _TX_KEY_S + (t_sync_s - t_sync_s[0])
    order = np.argsort(key, kind="stable")
    new = np.ones(order.size, dtype=bool)
    np.greater(np.diff(key[order]), SAME_REVOLUTION_S, out=new[1:])
    labels = np.empty(order.size, dtype=np.int64)
    labels[order] = np.cumsum(new) - 1
    return labels
