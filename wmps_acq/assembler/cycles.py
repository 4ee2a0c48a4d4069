"""Per-object cycle builder: strobes on the reference clock -> measurement cycles.

Cycle definition (docs/assembler.md): a *segment* of the cycle grid belongs to
one reference transmitter R (the slowest the object sees). Cycle k of a segment
spans [S_k, S_k+1), S_k the strobe of R's k-th revolution; R's own sweeps are
placed by rounding (their strobe *is* the boundary), every other sweep by the
interval its strobe falls in. Switching reference (R vanished, or a slower
transmitter appeared) starts a new segment at a predicted strobe of the new
reference later than every strobe already placed, so no sweep changes cycle.

Hot path (`add`): a few dict lookups, one float floor, a tuple append.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass

from wmps_acq.assembler.model import AssemblerConfig, AssemblerStats, CycleFrame, ReceiverId
from wmps_acq.assembler.open_cycle import OpenCycle, Row
from wmps_acq.errors import ConfigError

#: Strobes closer than this (s) with no period known are taken as the same revolution.
SAME_STROBE_S = 1e-4
#: Bits of (receiver << 8 | transmitter) in a duplicate key; receivers per object < 2**12.
RT_BITS = 20
MAX_RECEIVERS = 1 << (RT_BITS - 8)
#: Segments kept for late sweeps that belong before the newest reference switch.
MAX_SEGMENTS = 4
#: Warm-up strobe span, in units of `warmup_s`, after which a warm-up that found no
#: reference starts over (what it learnt is junk or from before a restart).
WARMUP_GIVE_UP = 10.0


class _TxPhase:
    """The newest strobe (reference clock, s) and the period (s) of one transmitter."""

    __slots__ = ("last_t", "n", "next_t", "period")

    def __init__(self, t: float, period: float) -> None:
        self.n = 0
        self.period = 0.0
        self.last_t = self.next_t = -math.inf
        self.advance(t, period)

    def advance(self, t: float, period: float) -> None:
        """A newer revolution at t; strobes after next_t belong to a still newer one."""
        self.last_t = t
        self.n += 1
        if period > 0.0:
            self.period = period
        self.next_t = t + max(0.5 * self.period, SAME_STROBE_S)


@dataclass(slots=True)
class _Segment:
    """A stretch of the cycle grid ruled by one reference transmitter."""

    ref: int
    t_from: float
    k_from: int
    anchor_t: float
    anchor_k: int
    period: float

    def index(self, t: float) -> int:
        return self.anchor_k + math.floor((t - self.anchor_t) / self.period)

    def start(self, k: int) -> float:
        return self.anchor_t + (k - self.anchor_k) * self.period


class ObjectCycles:
    """Cycle state of one object (or point); all times are reference-processor seconds."""

    def __init__(
        self,
        name: str,
        kind: str,
        receivers: Sequence[ReceiverId],
        config: AssemblerConfig,
        stats: AssemblerStats,
    ) -> None:
        self.name = name
        self.kind = kind
        self.receivers = tuple(receivers)
        if not 0 < len(self.receivers) <= MAX_RECEIVERS:
            raise ConfigError(f"assembler: {name!r} needs 1..{MAX_RECEIVERS} receivers")
        self.reference_processor = self.receivers[0][0]
        self._cfg = config
        self._max_rows = config.max_sweeps_per_receiver * len(self.receivers)
        self._stats = stats
        self._phase: dict[int, _TxPhase] = {}
        self._segs: list[_Segment] = []
        self._seg: _Segment | None = None  # the newest of _segs
        self._open: dict[int, OpenCycle] = {}
        self._floor = 0  # every cycle below this index is released
        self._k_max = -1
        self._host_k_max = math.inf
        self._max_t = -math.inf
        self._max_tx = -1
        self._first_t = math.inf
        self._far_run = 0
        self._history: deque[frozenset[int]] = deque(maxlen=config.expectation_cycles)
        self._expected: frozenset[int] = frozenset()
        self._per_tx: dict[int, int] = {}
        self._late_rts: set[int] = set()
        #: No open cycle's deadline is before this host time (may be early, never late).
        self.next_due = math.inf

    @property
    def n_open(self) -> int:
        return len(self._open)

    # ------------------------------------------------------------------ hot path
    def add(
        self,
        out: list[CycleFrame],
        r: int,
        tx: int,
        t: float,
        period_s: float,
        row: Row,
        t_sync: int,
        host: float,
    ) -> None:
        """Place one sweep (strobe `t` on the reference clock); append released cycles to out."""
        ph = self._phase.get(tx)
        new_rev = ph is None or t > ph.next_t
        seg = self._seg
        if seg is None:
            out += self._warm_up(tx, t, period_s, ph, new_rev)
            return
        # `_index_of` for the newest segment (nearly every sweep), inlined; a reference
        # strobe is the boundary itself, so it is placed by rounding (half a period on)
        ts = t if tx != seg.ref else t + 0.5 * seg.period
        if ts >= seg.t_from:
            k = seg.anchor_k + math.floor((ts - seg.anchor_t) / seg.period)
        else:
            k_or_none = self._index_of(tx, t)
            if k_or_none is None:
                out += self._before_grid(t)
                return
            k = k_or_none
        floor = self._floor
        if (k < floor or k > self._k_max + self._cfg.max_cycles_ahead) and not self._plausible(
            out, k, host
        ):
            return
        self._far_run = 0
        if new_rev:
            self._observe(tx, t, period_s, ph)
            self._maintain_reference(tx, t, k)
        rt = (r << 8) | tx
        if k < floor:
            self._late(rt)
            return
        cyc = self._open.get(k)
        if cyc is None:
            cyc = self._create(out, k, host)
        if cyc.closed:
            self._late(rt)
            return
        key = (t_sync << RT_BITS) | rt
        keys = cyc.keys
        if key in keys:
            self._stats.duplicates += 1
            return
        if len(keys) >= self._max_rows:
            self._stats.cycle_overflow += 1
            return
        keys.add(key)
        cyc.rows.append(row)
        self._stats.sweeps_accepted += 1
        if rt in cyc.expected:
            cyc.hits += 1
            if cyc.hits >= cyc.n_expected:
                self._close(cyc, host, complete=True)
                out += self._release()

    def _warm_up(
        self, tx: int, t: float, period_s: float, ph: _TxPhase | None, new_rev: bool
    ) -> list[CycleFrame]:
        """No grid yet: learn transmitters until a reference can be chosen."""
        if new_rev:
            self._observe(tx, t, period_s, ph)
            self._maybe_start()
        self._stats.warmup_discards += 1
        self._far_run += 1
        if (
            self._far_run >= self._cfg.resync_after
            and self._max_t - self._first_t > WARMUP_GIVE_UP * self._cfg.warmup_s
        ):
            # Still no reference after this many sweeps over this long: what was learnt is not
            # credible (junk timing, a restart during warm-up). Start the warm-up over.
            return self.reset()
        return []

    def _before_grid(self, t: float) -> list[CycleFrame]:
        """A strobe before the grid's start: warm-up leftovers, or (long before) a clock jump."""
        self._stats.warmup_discards += 1
        first = self._segs[0]
        if t > first.t_from - self._cfg.max_open_cycles * 4 * first.period:
            return []
        self._far_run += 1
        return self.reset() if self._far_run >= self._cfg.resync_after else []

    def _plausible(self, out: list[CycleFrame], k: int, host: float) -> bool:
        """Outside the usual window: a recent late sweep or a data gap is fine; a jump far away
        is counted (and on a run of them the grid restarts)."""
        if self._floor - self._cfg.max_open_cycles * 4 <= k <= self._ahead_limit(host):
            return True
        self._stats.out_of_window += 1
        self._far_run += 1
        if self._far_run >= self._cfg.resync_after:
            out += self.reset()
        return False

    def poll(self, host: float) -> list[CycleFrame]:
        """Close every cycle whose deadline (host clock) has passed; return cycles released."""
        if host < self.next_due:
            return []
        waiting = [c for c in self._open.values() if not c.closed]
        for cyc in waiting:
            if cyc.deadline <= host:
                self._close(cyc, host, complete=False)
        self.next_due = min((c.deadline for c in waiting if not c.closed), default=math.inf)
        return self._release()

    # ------------------------------------------------------------------ grid
    def _index_of(self, tx: int, t: float) -> int | None:
        k_next = None  # first index of the segment after `seg`
        for seg in reversed(self._segs):
            ts = t + 0.5 * seg.period if tx == seg.ref else t
            if ts >= seg.t_from:
                k = seg.index(ts)
                return k if k_next is None else min(k, k_next - 1)
            k_next = seg.k_from
        return None

    def _ahead_limit(self, host: float) -> float:
        """Highest plausible cycle index now: the newest opened one, plus the cycles the host
        clock says have elapsed since (a gap in the data), plus `max_cycles_ahead`."""
        elapsed = max(host - self._host_k_max, 0.0) / self._segs[-1].period
        return self._k_max + self._cfg.max_cycles_ahead + elapsed

    def _bounds(self, k: int) -> tuple[int, float, float]:
        """(reference transmitter, start, end) of cycle k."""
        segs = self._segs
        for i in range(len(segs) - 1, -1, -1):
            seg = segs[i]
            if k >= seg.k_from or i == 0:
                start = max(seg.start(k), seg.t_from)
                end = seg.start(k + 1)
                if i + 1 < len(segs) and k + 1 >= segs[i + 1].k_from:
                    end = segs[i + 1].t_from
                return seg.ref, start, end
        raise AssertionError("no segment")  # pragma: no cover - _segs is non-empty here

    def _observe(self, tx: int, t: float, period_s: float, ph: _TxPhase | None) -> None:
        """A new revolution of `tx` seen by this object."""
        if ph is None:
            self._phase[tx] = _TxPhase(t, period_s)
        else:
            ph.advance(t, period_s)
        if t > self._max_t:
            self._max_t = t
            self._max_tx = tx
        self._first_t = min(self._first_t, t)

    def _visible(self) -> list[tuple[float, int]]:
        """(period, tx) of transmitters with a known period seen recently."""
        horizon = self._cfg.reference_lost_periods
        return [
            (ph.period, tx)
            for tx, ph in self._phase.items()
            if ph.period > 0.0 and ph.n >= 2 and self._max_t - ph.last_t <= horizon * ph.period
        ]

    def _maybe_start(self) -> None:
        if self._max_t - self._first_t < self._cfg.warmup_s:
            return
        visible = self._visible()
        if visible:
            self._switch(max(visible)[1])

    def _maintain_reference(self, tx: int, t: float, k: int) -> None:
        seg = self._segs[-1]
        if tx == seg.ref:
            if t > seg.anchor_t:
                seg.anchor_t = t
                seg.anchor_k = k
                seg.period = self._phase[tx].period or seg.period
            return
        ph = self._phase[tx]
        ref_ph = self._phase.get(seg.ref)
        lost_after = self._cfg.reference_lost_periods * seg.period
        ref_lost = ref_ph is None or self._max_t - ref_ph.last_t > lost_after
        if ref_lost:
            visible = self._visible()
            if visible:
                self._switch(max(visible)[1])
                self._stats.reference_switches += 1
        elif ph.n >= 3 and ph.period > seg.period * 1.001:
            self._switch(tx)
            self._stats.reference_switches += 1

    def _switch(self, ref: int) -> None:
        """Start a segment ruled by `ref` at its first predicted strobe after every placed one."""
        ph = self._phase[ref]
        period = ph.period
        j = math.floor((self._max_t - ph.last_t) / period) + 1
        t_sw = ph.last_t + j * period
        if self._segs:
            # The cycle holding the newest placed strobe is the old grid's last; it ends at t_sw.
            k0 = self._index_of(self._max_tx, self._max_t)
            k0 = self._floor if k0 is None else k0 + 1
            last = self._open.get(k0 - 1)
            if last is not None:
                last.t_end = t_sw
        else:
            k0 = self._floor
        self._seg = _Segment(ref, t_sw, k0, t_sw, k0, period)
        self._segs.append(self._seg)
        self._far_run = 0
        del self._segs[:-MAX_SEGMENTS]
        self._k_max = max(self._k_max, k0 - 1)

    # ------------------------------------------------------------------ cycles
    def _create(self, out: list[CycleFrame], k: int, host: float) -> OpenCycle:
        while len(self._open) >= self._cfg.max_open_cycles:
            oldest = min((c for c in self._open.values() if not c.closed), key=lambda c: c.index)
            self._close(oldest, host, complete=False)
            self._stats.cycles_evicted += 1
            out += self._release()
        ref, start, end = self._bounds(k)
        cyc = OpenCycle(k, ref, start, end, host)
        cyc.deadline = host + self._cfg.deadline_s
        self.next_due = min(self.next_due, cyc.deadline)
        cyc.expected = self._expected
        cyc.n_expected = sum(
            n * self._strobes_in(tx, ref, start, end) for tx, n in self._per_tx.items()
        )
        self._open[k] = cyc
        if k > self._k_max:
            self._k_max = k
            self._host_k_max = host
        return cyc

    def _strobes_in(self, tx: int, ref: int, start: float, end: float) -> int:
        """Predicted revolutions of `tx` whose strobe lies in [start, end)."""
        if tx == ref:
            return 1
        ph = self._phase.get(tx)
        if ph is None or ph.period <= 0.0:
            return 0
        return math.ceil((end - ph.last_t) / ph.period) - math.ceil((start - ph.last_t) / ph.period)

    def _close(self, cyc: OpenCycle, host: float, *, complete: bool) -> None:
        cyc.closed = True
        cyc.complete = complete
        cyc.host_closed = host
        if complete:
            self._stats.cycles_complete += 1
        else:
            self._stats.cycles_deadline += 1

    def _release(self) -> list[CycleFrame]:
        """Hand out closed cycles in index order; an index never opened is skipped (a gap)."""
        out: list[CycleFrame] = []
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

    def _learn(self, seen: frozenset[int]) -> None:
        """Expectation for the next cycles: pairs seen in any of the recent closed cycles."""
        if self._late_rts:
            seen = seen | self._late_rts
            self._late_rts = set()
        self._history.append(seen)
        expected = frozenset().union(*self._history)
        if expected != self._expected:
            self._expected = expected
            per_tx: dict[int, int] = {}
            for rt in expected:
                per_tx[rt & 255] = per_tx.get(rt & 255, 0) + 1
            self._per_tx = per_tx

    def _frame(self, cyc: OpenCycle) -> CycleFrame:
        frame, seen, n_invalid = cyc.to_frame(
            self.name, self.kind, self.receivers, self.reference_processor
        )
        self._stats.invalid_planes += n_invalid
        self._learn(seen)
        return frame

    # ------------------------------------------------------------------ recovery
    def _late(self, rt: int) -> None:
        """A sweep for a cycle already closed. Counted, and remembered as seen: the expectation
        of the next cycles then waits for it (else a pair that always arrives after the rest
        of its cycle would never be used)."""
        self._stats.late += 1
        self._late_rts.add(rt)

    def reset(self) -> list[CycleFrame]:
        """Forget the grid (e.g. the reference processor restarted); numbering continues."""
        self._stats.grid_resets += 1
        for cyc in self._open.values():
            if not cyc.closed:
                self._close(cyc, cyc.host_first, complete=False)
        out = self._release()
        self._segs.clear()
        self._seg = None
        self._phase.clear()
        self._k_max = self._floor - 1
        self._host_k_max = math.inf
        self._max_t = -math.inf
        self._first_t = math.inf
        self._far_run = 0
        return out
