# cython: language_level=3, boundscheck=False, wraparound=False, cdivision=True, initializedcheck=False
"""Per-object cycle builder: strobes on the reference clock -> measurement cycles.

Cycle definition (docs/assembler.md): a *segment* of the cycle grid belongs to
one reference transmitter R (the slowest the object sees). Cycle k of a segment
spans [S_k, S_k+1), S_k the strobe of R's k-th revolution; R's own sweeps are
placed by rounding (their strobe *is* the boundary), every other sweep by the
interval its strobe falls in. Switching reference (R vanished, or a slower
transmitter appeared) starts a new segment at a predicted strobe of the new
reference later than every strobe already placed, so no sweep changes cycle.

Compiled (`cdef class`es, `cycles.pxd`): `add` runs for every sweep, called from
the compiled frame assembler with C values; nearly every sweep takes its common
case (newest segment, index in the window, an existing open cycle) with a few dict
lookups and no Python call. Cycle indices are C integers: a strobe more than 2**62
periods from the grid's anchor (garbage timing) is clipped there, which changes no
decision, as it is out of the window either way. The count of accepted sweeps is a
C counter here (`sweeps_accepted`), summed into the stats snapshot by the assembler.
"""

import math
from collections import deque
from collections.abc import Sequence

from libc.math cimport ceil, floor, fabs

from wmps_acq.assembler.open_cycle cimport OpenCycle

from wmps_acq.assembler.host_clock import HostClockFit
from wmps_acq.assembler.model import AssemblerConfig, AssemblerStats, CycleFrame, ReceiverId
from wmps_acq.errors import ConfigError

#: Strobes closer than this (s) with no period known are taken as the same revolution.
cdef double SAME_STROBE_S = 1e-4
#: Bits of (receiver << 8 | transmitter) in a duplicate key; receivers per object < 2**12.
cdef int RT_BITS = 20
cdef long long MAX_RECEIVERS = 1 << (RT_BITS - 8)
#: Segments kept for late sweeps that belong before the newest reference switch.
cdef Py_ssize_t MAX_SEGMENTS = 4
#: Warm-up strobe span, in units of `warmup_s`, after which a warm-up that found no
#: reference starts over (what it learnt is junk or from before a restart).
cdef double WARMUP_GIVE_UP = 10.0
#: Cycle indices are clipped to +-this (see the module docstring).
cdef double INDEX_LIMIT = 4611686018427387904.0  # 2**62
#: 2**53: below it a double holds every integer exactly.
cdef double EXACT_INT = 9007199254740992.0
cdef double INF = math.inf


cdef inline long long _floor_index(double x) noexcept:
    """floor(x) as a cycle index, clipped to +-2**62."""
    if x >= INDEX_LIMIT:
        return <long long> INDEX_LIMIT
    if x <= -INDEX_LIMIT or x != x:
        return -<long long> INDEX_LIMIT
    return <long long> floor(x)


cdef inline bint _le(long long k, double x) noexcept:
    """k <= x exactly, as Python compares an int with a float."""
    if x != x:
        return False
    if x >= 9223372036854775808.0:
        return True
    if x < -9223372036854775808.0:
        return False
    return k <= <long long> floor(x)


cdef class _TxPhase:
    """The newest strobe (reference clock, s) and the period (s) of one transmitter, and
    since when the object has seen it without a gap (`seen_from`)."""

    def __init__(self, double t, double period) -> None:
        self.n = 0
        self.period = 0.0
        self.last_t = self.next_t = -INF
        self.advance(t, period, 0.0)

    cdef void advance(self, double t, double period, double gap) noexcept:
        """A newer revolution at t; strobes after next_t belong to a still newer one. A
        strobe more than ``gap`` (s) after the one before starts a new unbroken run."""
        cdef double half
        if t - self.last_t > gap:
            self.seen_from = t
        self.last_t = t
        self.n += 1
        if period > 0.0:
            self.period = period
        half = 0.5 * self.period
        self.next_t = t + (SAME_STROBE_S if SAME_STROBE_S > half else half)


cdef class _Segment:
    """A stretch of the cycle grid ruled by one reference transmitter."""

    def __init__(
        self, long long ref, double t_from, long long k_from, double anchor_t,
        long long anchor_k, double period,
    ) -> None:
        self.ref = ref
        self.t_from = t_from
        self.k_from = k_from
        self.anchor_t = anchor_t
        self.anchor_k = anchor_k
        self.period = period


cdef class ObjectCycles:
    """Cycle state of one object (or point); all times are reference-processor seconds."""

    def __init__(
        self,
        name: str,
        kind: str,
        receivers: Sequence[ReceiverId],
        config: AssemblerConfig,
        stats: AssemblerStats,
        host_clock: HostClockFit | None = None,
    ) -> None:
        """``host_clock``: the fit of the reference processor's clock against the host's,
        whose mapping each frame carries (None: frames carry none)."""
        self.name = name
        self.kind = kind
        self.receivers = tuple(receivers)
        if not 0 < len(self.receivers) <= MAX_RECEIVERS:
            raise ConfigError(f"assembler: {name!r} needs 1..{MAX_RECEIVERS} receivers")
        self.reference_processor = self.receivers[0][0]
        self._host_clock = host_clock
        self._cfg = config
        self._max_rows = config.max_sweeps_per_receiver * len(self.receivers)
        self._max_open_cycles = config.max_open_cycles
        self._max_cycles_ahead = config.max_cycles_ahead
        self._resync_after = config.resync_after
        self._deadline_s = config.deadline_s
        self._warmup_s = config.warmup_s
        self._reference_lost_periods = config.reference_lost_periods
        self._stats = stats
        self._phase = {}
        self._segs = []
        self._seg = None  # the newest of _segs
        self._open = {}
        self._floor = 0  # every cycle below this index is released
        self._k_max = -1
        self._host_k_max = INF
        self._max_t = -INF
        self._max_tx = -1
        self._first_t = INF
        self._far_run = 0
        self._history = deque(maxlen=config.expectation_cycles)
        self._expected = frozenset()
        self._per_tx = {}
        self._late_rts = set()
        #: No open cycle's deadline is before this host time (may be early, never late).
        self.next_due = INF
        self.sweeps_accepted = 0

    @property
    def n_open(self) -> int:
        return len(self._open)

    # ------------------------------------------------------------------ hot path
    cdef int add(
        self, list out, long long r, long long tx, double t, double period_s,
        double sweep_period_s, double dt1, double dt2, double scale, double flags,
        double quality, double change, unsigned long long t_sync, double host,
    ) except -1:
        """Place one sweep (strobe `t` on the reference clock) with its row's fields; append
        released cycles to out. ``period_s`` (the transmitter's period as best known: the
        sweep's, else the measured one) schedules the cycles; ``sweep_period_s`` (the
        sweep's own, 0 when it carried none) goes into the row, for the scan angle."""
        cdef _TxPhase ph = self._phase.get(tx)
        cdef bint new_rev = ph is None or t > ph.next_t
        cdef _Segment seg = self._seg
        cdef double ts
        cdef long long k, floor_k, rt
        cdef OpenCycle cyc
        if seg is None:
            out += self._warm_up(tx, t, period_s, ph, new_rev)
            return 0
        # `_index_of` for the newest segment (nearly every sweep), inlined; a reference
        # strobe is the boundary itself, so it is placed by rounding (half a period on)
        ts = t if tx != seg.ref else t + 0.5 * seg.period
        if ts >= seg.t_from:
            k = seg.anchor_k + _floor_index((ts - seg.anchor_t) / seg.period)
        elif not self._index_of(tx, t, &k):
            out += self._before_grid(t)
            return 0
        floor_k = self._floor
        if (k < floor_k or k > self._k_max + self._max_cycles_ahead) and not self._plausible(
            out, k, host
        ):
            return 0
        self._far_run = 0
        if new_rev:
            self._observe(tx, t, period_s, ph)
            self._maintain_reference(tx, t, k)
        rt = (r << 8) | tx
        if k < floor_k:
            self._late(rt)
            return 0
        cyc = self._open.get(k)
        if cyc is None:
            cyc = self._create(out, k, host)
            if cyc is None:  # making room released the cycles past k
                self._late(rt)
                return 0
        if cyc.closed:
            self._late(rt)
            return 0
        if not cyc.add_key(t_sync, rt, cyc.n_rows < self._max_rows):
            self._stats.duplicates += 1
            return 0
        if cyc.n_rows >= self._max_rows:
            self._stats.cycle_overflow += 1
            return 0
        cyc.append(r, tx, t, dt1, dt2, scale, sweep_period_s, flags, quality, change)
        self.sweeps_accepted += 1
        if rt in cyc.expected:
            cyc.hits += 1
            if cyc.hits >= cyc._need:
                self._close(cyc, host, True)
                out += self._release()
        return 0

    cdef list _warm_up(self, long long tx, double t, double period_s, _TxPhase ph, bint new_rev):
        """No grid yet: learn transmitters until a reference can be chosen."""
        if new_rev:
            self._observe(tx, t, period_s, ph)
            self._maybe_start()
        self._stats.warmup_discards += 1
        self._far_run += 1
        if (
            self._far_run >= self._resync_after
            and self._max_t - self._first_t > WARMUP_GIVE_UP * self._warmup_s
        ):
            # Still no reference after this many sweeps over this long: what was learnt is not
            # credible (junk timing, a restart during warm-up). Start the warm-up over.
            return self.reset()
        return []

    cdef list _before_grid(self, double t):
        """A strobe before the grid's start: warm-up leftovers, or (long before) a clock jump."""
        cdef _Segment first = self._segs[0]
        self._stats.warmup_discards += 1
        if t > first.t_from - self._max_open_cycles * 4 * first.period:
            return []
        self._far_run += 1
        return self.reset() if self._far_run >= self._resync_after else []

    cdef bint _plausible(self, list out, long long k, double host) except -1:
        """Outside the usual window: a recent late sweep or a data gap is fine; a jump far away
        is counted (and on a run of them the grid restarts)."""
        if self._floor - self._max_open_cycles * 4 <= k and _le(k, self._ahead_limit(host)):
            return True
        self._stats.out_of_window += 1
        self._far_run += 1
        if self._far_run >= self._resync_after:
            out += self.reset()
        return False

    def poll(self, double host) -> list[CycleFrame]:
        """Close every cycle whose deadline (host clock) has passed; return cycles released."""
        cdef OpenCycle cyc
        cdef double due = INF
        if host < self.next_due:
            return []
        waiting = [c for c in self._open.values() if not (<OpenCycle> c).closed]
        for cyc in waiting:
            if cyc.deadline <= host:
                self._close(cyc, host, False)
        for cyc in waiting:
            if not cyc.closed and cyc.deadline < due:
                due = cyc.deadline
        self.next_due = due
        return self._release()

    # ------------------------------------------------------------------ grid
    cdef bint _index_of(self, long long tx, double t, long long* k) noexcept:
        """The index of a strobe at t (into k); False when it is before the grid."""
        cdef Py_ssize_t i
        cdef _Segment seg
        cdef double ts
        cdef bint has_next = False
        cdef long long k_next = 0  # first index of the segment after `seg`
        for i in range(len(self._segs) - 1, -1, -1):
            seg = <_Segment> self._segs[i]
            ts = t + 0.5 * seg.period if tx == seg.ref else t
            if ts >= seg.t_from:
                k[0] = seg.anchor_k + _floor_index((ts - seg.anchor_t) / seg.period)
                if has_next and k_next - 1 < k[0]:
                    k[0] = k_next - 1
                return True
            k_next = seg.k_from
            has_next = True
        return False

    cdef double _ahead_limit(self, double host) noexcept:
        """Highest plausible cycle index now: the newest opened one, plus the cycles the host
        clock says have elapsed since (a gap in the data), plus `max_cycles_ahead`."""
        cdef double gap = host - self._host_k_max
        cdef double elapsed = (0.0 if 0.0 > gap else gap) / (<_Segment> self._segs[len(self._segs) - 1]).period
        return <double> (self._k_max + self._max_cycles_ahead) + elapsed

    cdef void _observe(self, long long tx, double t, double period_s, _TxPhase ph) except *:
        """A new revolution of `tx` seen by this object."""
        if ph is None:
            self._phase[tx] = _TxPhase(t, period_s)
        else:
            # a gap that would have the reference taken for lost were it the reference
            ph.advance(t, period_s, self._reference_lost_periods * ph.period)
        if t > self._max_t:
            self._max_t = t
            self._max_tx = tx
        if t < self._first_t:
            self._first_t = t

    cdef list _visible(self):
        """(period, tx) of transmitters with a known period seen recently."""
        cdef _TxPhase ph
        cdef double horizon = self._reference_lost_periods
        return [
            (ph.period, tx)
            for tx, ph in self._phase.items()
            if ph.period > 0.0 and ph.n >= 2 and self._max_t - ph.last_t <= horizon * ph.period
        ]

    cdef void _maybe_start(self) except *:
        if self._max_t - self._first_t < self._warmup_s:
            return
        visible = self._visible()
        if visible:
            self._switch(max(visible)[1])

    cdef void _maintain_reference(self, long long tx, double t, long long k) except *:
        cdef _Segment seg = self._segs[len(self._segs) - 1]
        cdef _TxPhase ph, ref_ph
        cdef double lost_after
        cdef bint ref_lost
        if tx == seg.ref:
            if t > seg.anchor_t:
                seg.anchor_t = t
                seg.anchor_k = k
                ph = self._phase[tx]
                if ph.period != 0.0:
                    seg.period = ph.period
            return
        ph = self._phase[tx]
        ref_ph = self._phase.get(seg.ref)
        lost_after = self._reference_lost_periods * seg.period
        # Lost: gone that long while this transmitter went on being seen. Where nothing was
        # seen (the object occluded), the first strobe back is no sign of either.
        ref_lost = ref_ph is None or (
            self._max_t - ref_ph.last_t > lost_after and t - ph.seen_from > lost_after
        )
        if ref_lost:
            visible = self._visible()
            if visible:
                self._switch(max(visible)[1])
                self._stats.reference_switches += 1
        elif ph.n >= 3 and ph.period > seg.period * 1.001:
            self._switch(tx)
            self._stats.reference_switches += 1

    cdef void _switch(self, long long ref) except *:
        """Start a segment ruled by `ref` at its first predicted strobe after every placed one."""
        cdef _TxPhase ph = self._phase[ref]
        cdef double period = ph.period
        cdef double j = floor((self._max_t - ph.last_t) / period) + 1.0
        cdef double t_sw = ph.last_t + j * period
        cdef long long k0
        cdef OpenCycle last = None
        cdef _Segment old = self._seg
        cdef double s_next
        if self._segs:
            # The cycle holding the newest placed strobe is the old grid's last; it ends at t_sw.
            if self._index_of(self._max_tx, self._max_t, &k0):
                k0 += 1
                last = self._open.get(k0 - 1)
                if (last.closed if last is not None else k0 - 1 < self._floor):
                    # Closed already (complete before the switch): stretched, it would have
                    # the strobes of its new span come late. Where some are due in the old
                    # grid's next cycle, cut at t_sw, that one is the old grid's last instead.
                    if k0 <= old.k_from:
                        s_next = old.t_from
                    else:
                        s_next = old.anchor_t + <double> (k0 - old.anchor_k) * old.period
                    if s_next < t_sw and any(
                        self._strobes_in(tx, old.ref, ref, s_next, t_sw) > 0
                        for _, tx in self._visible()
                    ):
                        k0 += 1
                        last = self._open.get(k0 - 1)
            else:
                k0 = self._floor
                last = self._open.get(k0 - 1)
        else:
            k0 = self._floor
        self._seg = _Segment(ref, t_sw, k0, t_sw, k0, period)
        self._segs.append(self._seg)
        if last is not None:
            last.t_end = t_sw
            if not last.closed:  # it waits for the strobes of its new span
                self._expect(last)
        self._far_run = 0
        if len(self._segs) > MAX_SEGMENTS:
            del self._segs[: len(self._segs) - MAX_SEGMENTS]
        if k0 - 1 > self._k_max:
            self._k_max = k0 - 1

    # ------------------------------------------------------------------ cycles
    cdef OpenCycle _create(self, list out, long long k, double host):
        """Open cycle ``k``, first closing the oldest open cycles while the bound on open
        cycles is reached (released to ``out``); None where that released past ``k``."""
        cdef OpenCycle cyc, oldest
        cdef _Segment seg
        cdef Py_ssize_t i, n_segs = len(self._segs)
        cdef double start = 0.0, end = 0.0
        cdef long long ref = 0
        while len(self._open) >= self._max_open_cycles:
            oldest = None  # the lowest index not closed yet
            for cyc in self._open.values():
                if not cyc.closed and (oldest is None or cyc.index < oldest.index):
                    oldest = cyc
            if oldest is None:
                raise ValueError("no open cycle to evict")  # pragma: no cover - as min() did
            self._close(oldest, host, False)
            self._stats.cycles_evicted += 1
            out += self._release()
        if k < self._floor:
            # The eviction released complete cycles beyond k too: k's is too late to open
            # (below the floor, it would come out after them, out of index order).
            return None
        # (reference transmitter, start, end) of cycle k
        for i in range(n_segs - 1, -1, -1):
            seg = <_Segment> self._segs[i]
            if k >= seg.k_from or i == 0:
                start = seg.anchor_t + <double> (k - seg.anchor_k) * seg.period
                if seg.t_from > start:
                    start = seg.t_from
                end = seg.anchor_t + <double> (k + 1 - seg.anchor_k) * seg.period
                if i + 1 < n_segs and k + 1 >= (<_Segment> self._segs[i + 1]).k_from:
                    end = (<_Segment> self._segs[i + 1]).t_from
                ref = seg.ref
                break
        cyc = OpenCycle(k, ref, start, end, host)
        cyc.deadline = host + self._deadline_s
        if k > self._k_max + 1 and self._host_k_max < INF:
            # Ahead of the newest cycle: its deadline counts from when its data is due
            # (the host clock since the newest cycle opened), or a lone sweep with a wild
            # t_sync would close it at once and have the cycles before it skipped.
            due = self._host_k_max + <double> (k - self._k_max) * seg.period
            if due + self._deadline_s > cyc.deadline:
                cyc.deadline = due + self._deadline_s
        if cyc.deadline < self.next_due:
            self.next_due = cyc.deadline
        self._expect(cyc)
        self._open[k] = cyc
        if k > self._k_max:
            self._k_max = k
            self._host_k_max = host
        return cyc

    cdef void _expect(self, OpenCycle cyc) except *:
        """The sweeps ``cyc`` waits for: each expected pair once per strobe of its
        transmitter predicted in the cycle (`_strobes_in`)."""
        cdef _Segment seg
        cdef long long nxt = -1  # the reference of the segment starting at the cycle's end
        for seg in self._segs:
            if seg.k_from == cyc.index + 1 and seg.t_from == cyc.t_end:
                nxt = seg.ref
        n_expected = 0
        for tx, n in self._per_tx.items():
            n_expected += n * self._strobes_in(tx, cyc.ref, nxt, cyc.t_start, cyc.t_end)
        cyc.set_expected(self._expected, n_expected)

    cdef object _strobes_in(
        self, long long tx, long long ref, long long nxt, double start, double end
    ):
        """Predicted revolutions of `tx` placed in the cycle [start, end) of reference `ref`:
        those whose strobe lies in the span, a reference's by rounding. Within a segment the
        cycle's reference has one (its strobe is the start); in the old grid's last cycle
        before a switch (its end the strobe of `nxt`, the next segment's reference, which
        is -1 otherwise) it has every one from half a period before the start to the end:
        stretched, it holds two or more. The next reference's strobe at the end itself
        (placed by rounding) is the next segment's, so its count ends half a period before;
        counted up to the end, the float error of that strobe's prediction decided it."""
        cdef _TxPhase ph
        cdef double a, b
        if tx == ref and nxt < 0:
            return 1
        ph = self._phase.get(tx)
        if ph is None or ph.period <= 0.0:
            return 1 if tx == ref else 0
        if tx == ref:
            start -= 0.5 * ph.period
        if tx == nxt:
            end -= 0.5 * ph.period
        a = ceil((end - ph.last_t) / ph.period)
        b = ceil((start - ph.last_t) / ph.period)
        if fabs(a) < EXACT_INT and fabs(b) < EXACT_INT:
            return <long long> a - <long long> b
        return int(a) - int(b)  # as math.ceil's ints (and its errors on inf or nan)

    cdef void _close(self, OpenCycle cyc, double host, bint complete) except *:
        cyc.closed = True
        cyc.complete = complete
        cyc.host_closed = host
        if complete:
            self._stats.cycles_complete += 1
        else:
            self._stats.cycles_deadline += 1

    cdef list _release(self):
        """Hand out closed cycles in index order; an index never opened is skipped (a gap)."""
        cdef list out = []
        cdef OpenCycle cyc
        cdef long long k
        while self._open:
            k = min(self._open)
            cyc = self._open[k]
            if not cyc.closed:
                break
            del self._open[k]
            self._stats.cycles_skipped += k - self._floor
            self._floor = k + 1
            out.append(self._frame(cyc))
        return out

    cdef void _learn(self, frozenset seen) except *:
        """Expectation for the next cycles: pairs seen in any of the recent closed cycles."""
        cdef dict per_tx
        if self._late_rts:
            seen = seen | self._late_rts
            self._late_rts = set()
        history = self._history
        if 0 < len(history) == history.maxlen and seen == history[0]:
            history.append(seen)  # drops the one equal to it: the union stays as it was
            return
        history.append(seen)
        expected = frozenset().union(*history)
        if expected != self._expected:
            self._expected = expected
            per_tx = {}
            for rt in expected:
                per_tx[rt & 255] = per_tx.get(rt & 255, 0) + 1
            self._per_tx = per_tx

    cdef object _frame(self, OpenCycle cyc):
        frame, seen, n_invalid = cyc.to_frame(
            self.name, self.kind, self.receivers, self.reference_processor,
            None if self._host_clock is None else self._host_clock.mapping,
        )  # fmt: skip
        self._stats.invalid_planes += n_invalid
        self._learn(seen)
        return frame

    # ------------------------------------------------------------------ recovery
    cdef void _late(self, long long rt) except *:
        """A sweep for a cycle already closed. Counted, and remembered as seen: the expectation
        of the next cycles then waits for it (else a pair that always arrives after the rest
        of its cycle would never be used)."""
        self._stats.late += 1
        self._late_rts.add(rt)

    def reset(self) -> list[CycleFrame]:
        """Forget the grid (e.g. the reference processor restarted); numbering continues."""
        cdef OpenCycle cyc
        self._stats.grid_resets += 1
        for cyc in self._open.values():
            if not cyc.closed:
                self._close(cyc, cyc.host_first, False)
        out = self._release()
        self._segs.clear()
        self._seg = None
        self._phase.clear()
        self._k_max = self._floor - 1
        self._host_k_max = INF
        self._max_t = -INF
        self._first_t = INF
        self._far_run = 0
        return out
