"""Input configuration, output frames and counters of the frame assembler.

Other stages code against these types: the service maps its configuration onto
`AssemblerConfig`, the pose engine consumes `CycleFrame`, health publishing
reads `AssemblerStats`. Times are seconds on an object's *reference processor*
clock (the processor of its first receiver), after clock alignment.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, fields
from typing import Any

import numpy as np
import numpy.typing as npt

#: A receiver as the wire names it: (processor_id, channel).
ReceiverId = tuple[int, int]

#: Default processor timer frequency when neither configuration nor HELLO gives one (spec 3).
DEFAULT_TICK_HZ = 100_000_000.0

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
BoolArray = npt.NDArray[np.bool_]
UInt8Array = npt.NDArray[np.uint8]


@dataclass(frozen=True, slots=True)
class AssemblerConfig:
    """What the assembler needs to know; every limit is a memory bound (see docs/assembler.md).

    objects: name -> ordered receivers; the first receiver's processor is the
    object's reference clock. points: name -> one receiver (assembled like a
    one-receiver object). tick_hz: configured timer frequency per processor
    (wins over HELLO). deadline_s: host-clock time after a cycle's first
    arrival at which it is closed incomplete.
    """

    objects: Mapping[str, Sequence[ReceiverId]] = field(default_factory=dict)
    points: Mapping[str, ReceiverId] = field(default_factory=dict)
    tick_hz: Mapping[int, float] = field(default_factory=dict)
    deadline_s: float = 0.05
    #: The configured transmitter ids: a sweep of another (a neighbouring cell's transmitter
    #: that a receiver sees) is dropped and counted in `AssemblerStats.unknown_transmitters`,
    #: where it took part in the cycles, and as the slowest set their pace (a foreign 22
    #: rev/s transmitter cut the seed setup's 29 poses/s to 21). None: every transmitter.
    transmitters: frozenset[int] | None = None
    #: Open (unreleased) cycles kept per object; the oldest is closed when exceeded.
    max_open_cycles: int = 16
    #: Sweeps one cycle may hold per receiver (a flood of distinct timestamps stops here;
    #: a real cycle holds one or two revolutions of each transmitter).
    max_sweeps_per_receiver: int = 64
    #: Cycles ahead of the newest one a sweep may open (a corrupt far-future t_sync is dropped).
    max_cycles_ahead: int = 8
    #: Closed cycles whose (receiver, transmitter) pairs form the next cycles' expectation.
    expectation_cycles: int = 3
    #: Processors tracked individually in the unknown-receiver counter (rest pooled).
    max_unknown_processors: int = 64
    #: Strobe time span (s) an object observes before it chooses a reference and starts cycles.
    warmup_s: float = 0.1
    #: Reference transmitter periods without a strobe before another becomes reference.
    reference_lost_periods: float = 3.0
    #: Consecutive sweeps far outside the cycle window before an object restarts its cycle grid
    #: (a processor restart: its ticks jump back).
    resync_after: int = 64


@dataclass(frozen=True, slots=True)
class CycleFrame:
    """One measurement cycle of one object: every sweep whose strobe fell in it.

    Per-observation arrays share one length (one row per sweep used), sorted by
    (receiver, transmitter, t_sync_s). dt1_s/dt2_s and period_s are on the
    reference clock rate, so dt/period equals the processor's tick ratio;
    period_s is 0 when unknown (the pose engine then uses the nominal speed).
    A plane with dt >= period is marked invalid here (counted in stats).
    """

    object: str
    index: int
    reference_transmitter: int
    t_start_s: float
    t_end_s: float
    receiver: IntArray
    transmitter: IntArray
    t_sync_s: FloatArray
    dt1_s: FloatArray
    dt2_s: FloatArray
    period_s: FloatArray
    valid1: BoolArray
    valid2: BoolArray
    weak: BoolArray
    quality: UInt8Array
    #: Per row: the RMS relative change of its transmitter's period from one revolution to
    #: the next, as weighed when the sweep arrived (a young measurement's posterior mean, the
    #: most that counts as jitter before a few revolutions: `periods.RevolutionTracker`): the
    #: shared scan-angle error of a revolution is this times theta (`revolution_noise`).
    period_change_rms: FloatArray
    complete: bool
    #: Sweeps this cycle was expected to hold (0 while the object has no history yet).
    n_expected: int
    #: Expected (receiver index, transmitter id) pairs that delivered no sweep.
    missing: tuple[tuple[int, int], ...]
    #: "object" or "point".
    kind: str = "object"
    #: The object's receivers as (processor_id, channel), indexed by `receiver`.
    receivers: tuple[ReceiverId, ...] = ()
    reference_processor: int = 0
    #: Host clock: first sweep arrival and the moment the cycle closed (latency accounting).
    host_first_s: float = 0.0
    host_closed_s: float = 0.0
    #: The reference processor's clock on the host's monotonic clock when the cycle
    #: closed: host_monotonic_s ~= a + b * t as (a, b), from its HEARTBEATs
    #: (`host_clock.HostClockFit`), or None while it has none (too few heartbeats since
    #: start, a restart or an unlocked clock).
    host_clock: tuple[float, float] | None = None

    @property
    def n_sweeps(self) -> int:
        return int(self.receiver.shape[0])

    def __reduce__(self) -> tuple[Callable[..., CycleFrame], tuple[Any, ...]]:
        """Pickle the per-row arrays as one buffer (a cycle goes to a solver process).

        The default pickle reduces each of the eleven arrays on its own (~80 us per
        cycle on the event loop, ~40 us to load in the worker). A frame whose arrays
        have the documented dtypes and one length (every frame the assembler makes)
        is sent as its other fields and one buffer instead; any other frame is
        pickled field by field, as it is. Arrays come back writable, as an ordinary
        unpickled array is.
        """
        arrays = [getattr(self, name) for name in _ROW_ARRAYS]
        n = len(self.receiver)
        layout = zip(arrays, _ROW_DTYPES, strict=True)
        if all(a.dtype is dtype and a.shape == (n,) for a, dtype in layout):
            scalars = [getattr(self, name) for name in _SCALARS]
            return _rebuild_packed, (scalars, n, b"".join([a.tobytes() for a in arrays]))
        return _rebuild_fields, (tuple(getattr(self, f.name) for f in fields(self)),)


#: `CycleFrame`'s per-row arrays, their documented dtypes, and its other fields: the
#: order in which `CycleFrame.__reduce__` packs them.
_ROW_ARRAYS = (
    "receiver", "transmitter", "t_sync_s", "dt1_s", "dt2_s", "period_s", "period_change_rms",
    "valid1", "valid2", "weak", "quality",
)  # fmt: skip
_ROW_DTYPES = tuple(
    np.dtype(t) for t in [np.int64] * 2 + [np.float64] * 5 + [np.bool_] * 3 + [np.uint8]
)
_SCALARS = tuple(f.name for f in fields(CycleFrame) if f.name not in _ROW_ARRAYS)


def _rebuild_packed(scalars: list[object], n: int, rows: bytes) -> CycleFrame:
    """`CycleFrame.__reduce__`'s inverse for one buffer: views of one writable copy."""
    buffer = bytearray(rows)
    values: dict[str, object] = dict(zip(_SCALARS, scalars, strict=True))
    offset = 0
    for name, dtype in zip(_ROW_ARRAYS, _ROW_DTYPES, strict=True):
        values[name] = np.frombuffer(buffer, dtype, n, offset)
        offset += n * dtype.itemsize
    return CycleFrame(**values)  # type: ignore[arg-type]


def _rebuild_fields(values: tuple[object, ...]) -> CycleFrame:
    """`CycleFrame.__reduce__`'s inverse for a frame pickled field by field."""
    return CycleFrame(*values)  # type: ignore[arg-type]


@dataclass(slots=True)
class ClockSyncState:
    """Alignment of one processor to an object's reference processor.

    t_ref = t_proc + offset_s + drift * (t_proc - at_s); drift_ppm = drift * 1e6.
    """

    processor: int
    reference_processor: int
    usable: bool = False
    offset_s: float = 0.0
    at_s: float = 0.0
    drift_ppm: float = 0.0
    residual_s: float = 0.0
    matched_pairs: int = 0
    rejected_pairs: int = 0
    resets: int = 0
    #: The largest difference of the two processors' network/host latencies the latest
    #: lock can resolve for the transmitters they share (s): 0.1 s, or half the joint
    #: repeat period of their strobe pattern where that is under 0.2 s (40/50 rev/s:
    #: 0.05 s). Beyond it the lock is one repeat period off and nothing downstream can
    #: tell, so an operator has to compare it with the real latency difference.
    latency_limit_s: float = 0.1
    #: Locks the host clock alone decided between candidates one repeat period apart
    #: (since start): each may be a whole repeat period off if the latency difference
    #: exceeded `latency_limit_s`. 0 where the residues alone made the offset unique.
    host_decided: int = 0


@dataclass(frozen=True, slots=True)
class HostClockState:
    """One processor's clock on the host's monotonic clock (`host_clock.HostClockFit`).

    host_monotonic_s ~= processor_s + offset_s + drift_ppm * 1e-6 * (processor_s - at_s),
    at_s the newest heartbeat's processor time (drift_ppm: host seconds per processor
    second, less 1: about -30 for a processor 30 ppm fast). usable: a mapping is given.
    span_s: the processor time the window's heartbeats cover (drift is fitted from 10 s).
    delay_spread_s: the median height of the window's heartbeats above the fitted line
    (their typical delay beyond the fastest one's). resets: fits started over (restart,
    unlocked clock, tick_hz change).
    """

    processor: int
    samples: int = 0
    span_s: float = 0.0
    usable: bool = False
    offset_s: float = 0.0
    at_s: float = 0.0
    drift_ppm: float = 0.0
    delay_spread_s: float = 0.0
    resets: int = 0


@dataclass(slots=True)
class AssemblerStats:
    """Counters; a snapshot is returned by `FrameAssembler.stats` (dataclasses.asdict works)."""

    sweeps_in: int = 0
    sweeps_accepted: int = 0
    duplicates: int = 0
    late: int = 0
    unknown_receivers: dict[int, int] = field(default_factory=dict)
    unknown_receivers_pooled: int = 0
    #: The channels of those sweeps, ascending, per processor that the configuration has
    #: receivers on (the channel missing from it, or a mistyped one: the warning names
    #: them); at most 256 each.
    unknown_channels: dict[int, list[int]] = field(default_factory=dict)
    #: Sweeps of configured receivers from a transmitter not configured, per its id (at most
    #: 256 keys: the id is one byte): not used.
    unknown_transmitters: dict[int, int] = field(default_factory=dict)
    unlocked_discards: int = 0
    unsynced_discards: int = 0
    warmup_discards: int = 0
    out_of_window: int = 0
    #: Sweeps dropped because their cycle already held `max_sweeps_per_receiver` per receiver.
    cycle_overflow: int = 0
    invalid_planes: int = 0
    #: Structured-array rows with a field the wire cannot carry (a library caller's: a
    #: channel of 256, a negative t_sync or delay), dropped; a `Sweep` cannot hold one.
    invalid_sweeps: int = 0
    cycles_complete: int = 0
    cycles_deadline: int = 0
    cycles_evicted: int = 0
    cycles_skipped: int = 0
    grid_resets: int = 0
    #: Processor timers seen jumping back (restart): their grids and clock fits start over.
    processor_restarts: int = 0
    #: Sweeps whose strobe was far before the newest, held until the next strobe showed a
    #: restart (its first revolution) or not (a lone bad t_sync): not used.
    doubted_strobes: int = 0
    #: Sweeps whose period was more than 1 % from the transmitter's measured one: not used.
    implausible_periods: int = 0
    reference_switches: int = 0
    heartbeats_unknown: int = 0
    #: Sweeps per transmitter from configured receivers and transmitters (after the clock
    #: lock check: an unlocked processor's sweeps are in `unlocked_discards`, before the
    #: sync checks).
    tx_sweeps: dict[int, int] = field(default_factory=dict)
    tx_period_s: dict[int, float] = field(default_factory=dict)
    #: Transmitter -> its measured revolution-to-revolution period jitter (1-sigma, ppm; the
    #: quantity `[solver] period_jitter_ppm` states), once enough revolutions were seen.
    tx_period_jitter_ppm: dict[int, float] = field(default_factory=dict)
    #: Processor -> (tick_hz in use, where it came from: "config", "hello" or "default").
    tick_hz: dict[int, tuple[float, str]] = field(default_factory=dict)
    #: Processor -> HELLO tick_hz that disagrees with the configured one.
    tick_hz_mismatch: dict[int, float] = field(default_factory=dict)
    clock_unlocked: dict[int, bool] = field(default_factory=dict)
    #: "processor->reference_processor" -> alignment state.
    clock_sync: dict[str, ClockSyncState] = field(default_factory=dict)
    #: Processor -> its clock on the host's monotonic clock, from its HEARTBEATs (a pose's
    #: t_unix comes from its reference processor's).
    host_clock: dict[int, HostClockState] = field(default_factory=dict)
