# cython: language_level=3, boundscheck=False, wraparound=False, cdivision=True, initializedcheck=False
"""The frame assembler: WSP/1 sweeps in arrival order -> per-object measurement cycles.

Pure logic with an injected clock: every input carries the host receive time
(live or recorded), nothing here reads a clock or does I/O, so replay gives the
same cycles as the live run did. Routing, processor state and clock alignment
live here; the cycle grid of each object is `cycles.ObjectCycles`.

Compiled, with the cycle grid, the open cycle and the revolution tracker (their
`.pxd`): per sweep, `feed_messages` reads a `Sweep`'s C fields (`sweep.pxd`) and the
route, processor, tracker and cycle grid are reached without a Python call; only
the clock alignment (per new revolution of a multi-processor object, and its fit's
three attributes per sweep), HEARTBEAT, HELLO, restarts and the health snapshot
remain Python-level work. The sweep counter is a C counter, put into the snapshot.

Each HEARTBEAT also feeds its processor's host-clock fit (`host_clock.py`); each object
holds its reference processor's fit, and every frame it closes carries the fit's mapping
then (`CycleFrame.host_clock`).
"""

import bisect
import copy
import math
from collections.abc import Sequence

import numpy as np
import numpy.typing as npt

from wmps_acq.assembler.cycles cimport ObjectCycles
from wmps_acq.assembler.periods cimport REV_DOUBTED, REV_OLD, REV_RESTARTED, RevolutionTracker
from wmps_acq.protocol.sweep cimport Sweep

from wmps_acq.assembler.clock_sync import ClockSync
from wmps_acq.assembler.host_clock import HostClockFit
from wmps_acq.assembler.model import (
    DEFAULT_TICK_HZ,
    AssemblerConfig,
    AssemblerStats,
    CycleFrame,
    ReceiverId,
)
from wmps_acq.errors import ConfigError
from wmps_acq.protocol.messages import Heartbeat, Hello, Message

#: The wire's field ranges (SWEEP: u16 processor, u8 channel and transmitter, u32
#: revolution, delays and period, u8 flags and quality).
cdef long long U8_MAX = 0xFF, U16_MAX = 0xFFFF, U32_MAX = 0xFFFFFFFF

#: Field order of `Sweep` (and of a batch array's fields), the argument order of `_feed`.
SWEEP_FIELDS = (
    "processor_id",
    "channel",
    "transmitter_id",
    "revolution",
    "t_sync",
    "dt1",
    "dt2",
    "period",
    "flags",
    "quality",
)


cdef class _Processor:
    """State of one configured processor: timer frequency, lock, per-transmitter revolutions."""

    cdef long long id
    cdef double tick_hz
    cdef str tick_source
    cdef bint unlocked
    cdef dict revs

    def __init__(self, pid: int, tick_hz: float | None) -> None:
        self.id = pid
        self.tick_hz = float(tick_hz) if tick_hz else DEFAULT_TICK_HZ
        self.tick_source = "config" if tick_hz else "default"
        self.unlocked = False
        self.revs: dict[int, RevolutionTracker] = {}


cdef class _Route:
    """Where a receiver's sweeps go: object, receiver index, processor, clock map or None."""

    cdef ObjectCycles obj
    cdef long long r
    cdef _Processor proc
    cdef object al

    def __init__(self, ObjectCycles obj, long long r, _Processor proc, object al) -> None:
        self.obj = obj
        self.r = r
        self.proc = proc
        self.al = al


cdef class FrameAssembler:
    """Groups sweeps into cycles per object by processor time (docs/assembler.md).

    `feed_*` return the cycles that closed because they became complete (and
    any held behind them); `poll(host_time_s)` closes cycles whose deadline
    passed. Frames of one object come out in index order.
    """

    cdef object _cfg, _stats, _sync
    cdef unsigned char _known_tx[256]  # 1 where a transmitter id is configured
    cdef double _next_due
    cdef dict _procs, _routes, _host_clocks
    cdef list _objects
    cdef long long _sweeps_in

    def __init__(self, config: AssemblerConfig) -> None:
        self._cfg = config
        self._stats = AssemblerStats()
        groups: list[tuple[str, str, Sequence[ReceiverId]]] = [
            (name, "object", rx) for name, rx in config.objects.items()
        ]
        groups += [(name, "point", [rx]) for name, rx in config.points.items()]
        pairs: list[tuple[int, int]] = []
        for name, _, receivers in groups:
            if not receivers:
                raise ConfigError(f"assembler: {name!r} has no receivers")
            if any(not (0 <= p < 65536 and 0 <= ch < 256) for p, ch in receivers):
                raise ConfigError(f"assembler: {name!r} has a receiver id out of range")
            ref = receivers[0][0]
            pairs += [(p, ref) for p, _ in receivers if p != ref]
        self._sync = ClockSync(pairs)
        known = config.transmitters
        for tx in range(256):
            self._known_tx[tx] = known is None or tx in known
        self._sweeps_in = 0
        #: No object has a deadline before this host time (may be early, never late).
        self._next_due = math.inf
        self._procs: dict[int, _Processor] = {}
        self._objects: list[ObjectCycles] = []
        self._routes: dict[int, _Route] = {}  # key: processor << 8 | channel
        self._host_clocks: dict[int, HostClockFit] = {
            p: HostClockFit(p) for _, _, receivers in groups for p, _ in receivers
        }
        cdef ObjectCycles obj
        cdef _Processor proc
        for name, kind, receivers in groups:
            obj = ObjectCycles(
                name, kind, receivers, config, self._stats, self._host_clocks[receivers[0][0]]
            )
            self._objects.append(obj)
            for r, (p, ch) in enumerate(receivers):
                if (p << 8) | ch in self._routes:
                    raise ConfigError(f"assembler: receiver {p}:{ch} is used twice")
                proc = self._procs.get(p)
                if proc is None:
                    proc = self._procs[p] = _Processor(p, config.tick_hz.get(p))
                aligner = self._sync.aligners.get((p, obj.reference_processor))
                self._routes[(p << 8) | ch] = _Route(obj, r, proc, aligner)

    # ------------------------------------------------------------------ inputs
    def feed_sweep(self, sweep: Sweep, host_time_s: float) -> list[CycleFrame]:
        """One decoded SWEEP and its host receive time (s)."""
        cdef list out = []
        self._feed_one(out, sweep, host_time_s)
        return out

    def feed_messages(self, messages: Sequence[Message], host_time_s: float) -> list[CycleFrame]:
        """The decoded messages of one arrival (any mix of SWEEP, HEARTBEAT, HELLO), in order.

        The same as calling `feed_sweep` / `feed_heartbeat` / `feed_hello` for each, in
        one call: per sweep the dispatch and result-list overhead is what it saves.
        """
        cdef list out = []
        cdef double host = host_time_s
        for m in messages:
            if isinstance(m, Sweep):  # (a subclass has the same fields)
                self._feed_one(out, m, host)
            elif isinstance(m, Heartbeat):
                self.feed_heartbeat(m, host_time_s)  # (it closes no frames)
            elif isinstance(m, Hello):
                self._hello(out, m)
        return out

    def feed_sweeps(
        self, sweeps: npt.NDArray[np.void], host_time_s: float | npt.NDArray[np.float64]
    ) -> list[CycleFrame]:
        """A structured array of sweeps (fields named as `Sweep`'s), in arrival order.

        host_time_s: one time for the whole batch, or one per row.
        """
        cdef list out = []
        cdef tuple row
        rows = sweeps[list(SWEEP_FIELDS)].tolist()
        hosts = np.broadcast_to(np.asarray(host_time_s, dtype=np.float64), (len(rows),)).tolist()
        for row, host in zip(rows, hosts, strict=True):
            self._feed_fields(out, row[0], row[1], row[2], row[3], row[4], row[5], row[6],
                              row[7], row[8], row[9], host)  # fmt: skip
        return out

    def feed_heartbeat(self, hb: Heartbeat, host_time_s: float) -> list[CycleFrame]:
        """HEARTBEAT: its clock-unlocked bit gates that processor's sweeps until cleared;
        its ticks and ``host_time_s`` feed the processor's host-clock fit.

        Returns no frames (deadlines are `poll`'s job); the list keeps the feed API uniform.
        """
        cdef _Processor proc = self._procs.get(hb.processor_id)
        if proc is None:
            self._stats.heartbeats_unknown += 1
        else:
            if proc.unlocked and not hb.clock_unlocked and self._sync.involves(proc.id):
                # its clock may have stepped while unlocked, by less than a pair's absence
                # shows: the fits it takes part in wait for a pair to confirm them
                self._sync.relocked(proc.id)
            proc.unlocked = hb.clock_unlocked
            self._host_clocks[proc.id].observe(
                hb.ticks, proc.tick_hz, host_time_s, hb.clock_unlocked
            )
        return []

    def feed_hello(self, hello: Hello, host_time_s: float) -> list[CycleFrame]:
        """HELLO: the processor's tick_hz, used unless the configuration names one.

        A tick_hz different from the one in use rescales that processor's seconds, so its
        timing state starts over as after a restart; the frames this closes are returned.
        """
        cdef list out = []
        self._hello(out, hello)
        return out

    cdef void _hello(self, list out, hello: Hello) except *:
        """`feed_hello`'s work, the frames it closes added to ``out``."""
        cdef _Processor proc = self._procs.get(hello.processor_id)
        cdef RevolutionTracker trk
        if proc is None or hello.tick_hz <= 0:
            return
        tick_hz = float(hello.tick_hz)
        if proc.tick_source == "config":
            if tick_hz != proc.tick_hz:
                self._stats.tick_hz_mismatch[proc.id] = tick_hz
        elif tick_hz != proc.tick_hz or proc.tick_source != "hello":
            changed = tick_hz != proc.tick_hz
            proc.tick_hz = tick_hz
            proc.tick_source = "hello"
            if changed:  # the fit's processor seconds were of the old rate
                self._host_clocks[proc.id].reset()
            if changed and any((<RevolutionTracker> trk).revolutions for trk in proc.revs.values()):
                self._restarted(out, proc, None)

    def poll(self, host_time_s: float) -> list[CycleFrame]:
        """Close every cycle whose deadline (host clock, s) has passed."""
        cdef list out = []
        cdef ObjectCycles obj
        cdef double due = math.inf
        if host_time_s < self._next_due:
            return out
        for obj in self._objects:
            out += obj.poll(host_time_s)
        for obj in self._objects:
            if obj.next_due < due:
                due = obj.next_due
        self._next_due = due
        return out

    # ------------------------------------------------------------------ hot path
    cdef int _feed_one(self, list out, Sweep s, double host) except -1:
        """`_feed` with a `Sweep`'s fields: C integers of the wire's widths, so within its
        ranges by their type (a SWEEP the wire cannot carry cannot be built)."""
        self._sweeps_in += 1
        return self._feed(
            out, s.processor_id, s.channel, s.transmitter_id, s.revolution, s.t_sync,
            s.dt1, s.dt2, s.period, s.flags, s.quality, host,
        )  # fmt: skip

    cdef int _feed_fields(
        self, list out, object p, object ch, object tx, object rev, object t_sync,
        object dt1, object dt2, object period, object flags, object quality, double host,
    ) except -1:  # fmt: skip
        """One structured-array row's fields as Python numbers (`feed_sweeps`), checked
        against the wire's ranges, then `_feed`. Only a library caller's array can hold a
        row that fails (a `Sweep` cannot: its fields have the wire's widths): it is
        counted and dropped, because a channel of 256 would route it to channel 0 of the
        next processor, a negative delay give a plane on the wrong side, and a value no C
        field holds (a negative t_sync, one past 64 bits, not a number) would raise and
        lose the rest of its batch."""
        cdef long long cp, cch, ctx, crev
        cdef unsigned long long ct
        cdef double d1, d2, per, fl, q
        cdef bint valid
        self._sweeps_in += 1
        try:
            cp, cch, ctx, crev, ct = p, ch, tx, rev, t_sync
            d1, d2, per, fl, q = dt1, dt2, period, flags, quality
            valid = (
                0 <= cp <= U16_MAX and 0 <= cch <= U8_MAX and 0 <= ctx <= U8_MAX
                and 0 <= crev <= U32_MAX and 0.0 <= d1 <= U32_MAX and 0.0 <= d2 <= U32_MAX
                and 0.0 <= per <= U32_MAX and 0.0 <= fl <= U8_MAX and 0.0 <= q <= U8_MAX
            )  # fmt: skip
        except (OverflowError, TypeError, ValueError):
            valid = False
        if not valid:
            self._stats.invalid_sweeps += 1
            return 0
        return self._feed(out, cp, cch, ctx, crev, ct, d1, d2, per, fl, q, host)

    cdef int _feed(
        self, list out, long long p, long long ch, long long tx, long long rev,
        unsigned long long t_sync, double dt1, double dt2, double period, double flags,
        double quality, double host,
    ) except -1:  # fmt: skip
        """One sweep within the wire's ranges (integer fields as on the wire; the ones a
        row holds as doubles)."""
        cdef _Route route
        cdef _Processor proc
        cdef RevolutionTracker trk
        cdef ObjectCycles obj
        cdef double tick_hz, t, scale, rate
        cdef int status
        route = self._routes.get((p << 8) | ch)
        if route is None:
            self._unknown(p, ch)
            return 0
        obj = route.obj
        proc = route.proc
        if not self._known_tx[tx]:
            counts = self._stats.unknown_transmitters
            counts[tx] = counts.get(tx, 0) + 1
            return 0
        if proc.unlocked:
            self._stats.unlocked_discards += 1
            return 0
        trk = proc.revs.get(tx)
        if trk is None:
            trk = proc.revs[tx] = RevolutionTracker()
        trk.sweeps += 1
        tick_hz = proc.tick_hz
        t = <double> t_sync / tick_hz
        # Most sweeps repeat the revolution another channel of this processor just reported.
        if rev != trk.last_revolution:
            status = trk.observe(rev, t_sync, period)
            if status == REV_DOUBTED:  # far back: a restart's first strobe, or a bad one
                self._stats.doubted_strobes += 1
                return 0
            if status == REV_RESTARTED:
                self._restarted(out, proc, trk)
            if status != REV_OLD and self._sync.involves(p):
                self._sync.on_strobe(p, tx, t, trk.period_ticks / tick_hz, host)
        if period != 0.0 and not trk.plausible(period):
            # a period no transmitter spins at (a missed strobe's double, a wild field):
            # the scan angles it gives are wrong by as much (WSP/1 section 1)
            self._stats.implausible_periods += 1
            return 0
        al = route.al
        if al is None:
            scale = 1.0 / tick_hz
        elif al.usable:
            rate = al.rate
            t = rate * t + <double> al.intercept
            scale = rate / tick_hz
        else:
            self._stats.unsynced_discards += 1
            return 0
        # The cycles are scheduled by the best period known, but a sweep's row keeps its own:
        # a period of 0 is unknown (WSP/1 section 1), its scan angle comes from the
        # transmitter's configured speed, or the plane is discarded without one, even where
        # the period has been measured here: the protocol and the contract define that
        # angle so, and calibration computes it the same way.
        obj.add(
            out, route.r, tx, t, (period if period != 0.0 else trk.period_ticks) * scale,
            period * scale, dt1, dt2, scale, flags, quality, trk.change_rms, t_sync, host,
        )  # fmt: skip
        if obj.next_due < self._next_due:
            self._next_due = obj.next_due
        return 0

    cdef void _restarted(self, list out, _Processor proc, RevolutionTracker current) except *:
        """`proc`'s ticks jumped back (a restart): its strobe history, clock fits and the
        cycle grids it is the reference of are void."""
        self._stats.processor_restarts += 1
        cdef RevolutionTracker trk
        cdef ObjectCycles obj
        for trk in proc.revs.values():
            if trk is not current:  # it holds the first strobe after the restart
                trk.forget()
        if self._sync.involves(proc.id):
            self._sync.restarted(proc.id)
        self._host_clocks[proc.id].reset()  # before its next heartbeat shows it
        for obj in self._objects:
            if obj.reference_processor == proc.id:
                out += obj.reset()

    cdef void _unknown(self, long long p, long long ch) except *:
        counts = self._stats.unknown_receivers
        if p in counts or len(counts) < self._cfg.max_unknown_processors:
            counts[p] = counts.get(p, 0) + 1
        else:
            self._stats.unknown_receivers_pooled += 1
        if p in self._procs:  # a configured processor: which of its channels is missing
            channels = self._stats.unknown_channels.setdefault(p, [])
            if ch not in channels:  # at most 256 (the channel is one byte)
                bisect.insort(channels, ch)

    # ------------------------------------------------------------------ health
    def open_cycles(self) -> dict[str, int]:
        """Cycles held per object or point (bounded by `max_open_cycles`)."""
        return {(<ObjectCycles> obj).name: obj.n_open for obj in self._objects}

    @property
    def sweeps_in(self) -> int:
        """SWEEPs fed so far (the `stats` counter, without the snapshot's copy)."""
        return self._sweeps_in

    @property
    def stats(self) -> AssemblerStats:
        """A snapshot of the counters (safe to keep; later feeding does not change it)."""
        cdef _Processor proc
        cdef RevolutionTracker trk
        snap = copy.deepcopy(self._stats)
        snap.sweeps_in = self._sweeps_in
        snap.sweeps_accepted = sum((<ObjectCycles> obj).sweeps_accepted for obj in self._objects)
        jitter_samples: dict[int, int] = {}
        for proc in self._procs.values():
            snap.tick_hz[proc.id] = (proc.tick_hz, proc.tick_source)
            snap.clock_unlocked[proc.id] = proc.unlocked
            for tx, trk in proc.revs.items():
                snap.tx_sweeps[tx] = snap.tx_sweeps.get(tx, 0) + trk.sweeps
                if trk.period_ticks > 0.0:
                    snap.tx_period_s[tx] = trk.period_ticks / proc.tick_hz
                jitter = trk.jitter_ppm
                if jitter is not None and jitter_samples.get(tx, 0) < trk.jitter_samples:
                    snap.tx_period_jitter_ppm[tx] = jitter  # of the processor that saw most
                    jitter_samples[tx] = trk.jitter_samples
        for (p, q), al in self._sync.aligners.items():
            snap.clock_sync[f"{p}->{q}"] = al.state()
        snap.host_clock = {p: fit.state() for p, fit in self._host_clocks.items()}
        return snap
