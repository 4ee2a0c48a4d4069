"""The frame assembler: WSP/1 sweeps in arrival order -> per-object measurement cycles.

Pure logic with an injected clock: every input carries the host receive time
(live or recorded), nothing here reads a clock or does I/O, so replay gives the
same cycles as the live run did. Routing, processor state and clock alignment
live here; the cycle grid of each object is `cycles.ObjectCycles`.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Sequence

import numpy as np
import numpy.typing as npt

from wmps_acq.assembler.clock_sync import ClockAligner, ClockSync
from wmps_acq.assembler.cycles import ObjectCycles
from wmps_acq.assembler.model import (
    DEFAULT_TICK_HZ,
    AssemblerConfig,
    AssemblerStats,
    CycleFrame,
    ReceiverId,
)
from wmps_acq.assembler.periods import OLD, RESTARTED, RevolutionTracker
from wmps_acq.errors import ConfigError
from wmps_acq.protocol.messages import Heartbeat, Hello, Message, Sweep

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


class _Processor:
    """State of one configured processor: timer frequency, lock, per-transmitter revolutions."""

    __slots__ = ("id", "revs", "tick_hz", "tick_source", "unlocked")

    def __init__(self, pid: int, tick_hz: float | None) -> None:
        self.id = pid
        self.tick_hz = float(tick_hz) if tick_hz else DEFAULT_TICK_HZ
        self.tick_source = "config" if tick_hz else "default"
        self.unlocked = False
        self.revs: dict[int, RevolutionTracker] = {}


#: Where a receiver's sweeps go: (object, receiver index, processor, clock map or None).
_Route = tuple[ObjectCycles, int, _Processor, ClockAligner | None]


class FrameAssembler:
    """Groups sweeps into cycles per object by processor time (docs/assembler.md).

    `feed_*` return the cycles that closed because they became complete (and
    any held behind them); `poll(host_time_s)` closes cycles whose deadline
    passed. Frames of one object come out in index order.
    """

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
        #: No object has a deadline before this host time (may be early, never late).
        self._next_due = math.inf
        self._procs: dict[int, _Processor] = {}
        self._objects: list[ObjectCycles] = []
        self._routes: dict[int, _Route] = {}  # key: processor << 8 | channel
        for name, kind, receivers in groups:
            obj = ObjectCycles(name, kind, receivers, config, self._stats)
            self._objects.append(obj)
            for r, (p, ch) in enumerate(receivers):
                if (p << 8) | ch in self._routes:
                    raise ConfigError(f"assembler: receiver {p}:{ch} is used twice")
                proc = self._procs.get(p)
                if proc is None:
                    proc = self._procs[p] = _Processor(p, config.tick_hz.get(p))
                aligner = self._sync.aligners.get((p, obj.reference_processor))
                self._routes[(p << 8) | ch] = (obj, r, proc, aligner)

    # ------------------------------------------------------------------ inputs
    def feed_sweep(self, sweep: Sweep, host_time_s: float) -> list[CycleFrame]:
        """One decoded SWEEP and its host receive time (s)."""
        s = sweep
        out: list[CycleFrame] = []
        self._feed(
            out, s.processor_id, s.channel, s.transmitter_id, s.revolution, s.t_sync,
            s.dt1, s.dt2, s.period, s.flags, s.quality, host_time_s,
        )  # fmt: skip
        return out

    def feed_messages(self, messages: Sequence[Message], host_time_s: float) -> list[CycleFrame]:
        """The decoded messages of one arrival (any mix of SWEEP, HEARTBEAT, HELLO), in order.

        The same as calling `feed_sweep` / `feed_heartbeat` / `feed_hello` for each, in
        one call: per sweep the dispatch and result-list overhead is what it saves.
        """
        out: list[CycleFrame] = []
        feed = self._feed
        for m in messages:
            if type(m) is Sweep:
                feed(
                    out, m.processor_id, m.channel, m.transmitter_id, m.revolution, m.t_sync,
                    m.dt1, m.dt2, m.period, m.flags, m.quality, host_time_s,
                )  # fmt: skip
            elif isinstance(m, Sweep):  # a subclass: same fields
                out += self.feed_sweep(m, host_time_s)
            elif isinstance(m, Heartbeat):
                out += self.feed_heartbeat(m, host_time_s)
            elif isinstance(m, Hello):
                out += self.feed_hello(m, host_time_s)
        return out

    def feed_sweeps(
        self, sweeps: npt.NDArray[np.void], host_time_s: float | npt.NDArray[np.float64]
    ) -> list[CycleFrame]:
        """A structured array of sweeps (fields named as `Sweep`'s), in arrival order.

        host_time_s: one time for the whole batch, or one per row.
        """
        rows: list[tuple[int, int, int, int, int, int, int, int, int, int]]
        rows = sweeps[list(SWEEP_FIELDS)].tolist()
        hosts = np.broadcast_to(np.asarray(host_time_s, dtype=np.float64), (len(rows),)).tolist()
        out: list[CycleFrame] = []
        feed = self._feed
        for row, host in zip(rows, hosts, strict=True):
            feed(out, *row, host)
        return out

    def feed_heartbeat(self, hb: Heartbeat, host_time_s: float) -> list[CycleFrame]:
        """HEARTBEAT: its clock-unlocked bit gates that processor's sweeps until cleared.

        Returns no frames (deadlines are `poll`'s job); the list keeps the feed API uniform.
        """
        proc = self._procs.get(hb.processor_id)
        if proc is None:
            self._stats.heartbeats_unknown += 1
        else:
            proc.unlocked = hb.clock_unlocked
        return []

    def feed_hello(self, hello: Hello, host_time_s: float) -> list[CycleFrame]:
        """HELLO: the processor's tick_hz, used unless the configuration names one.

        A tick_hz different from the one in use rescales that processor's seconds, so its
        timing state starts over as after a restart; the frames this closes are returned.
        """
        out: list[CycleFrame] = []
        proc = self._procs.get(hello.processor_id)
        if proc is None or hello.tick_hz <= 0:
            return out
        tick_hz = float(hello.tick_hz)
        if proc.tick_source == "config":
            if tick_hz != proc.tick_hz:
                self._stats.tick_hz_mismatch[proc.id] = tick_hz
        elif tick_hz != proc.tick_hz or proc.tick_source != "hello":
            changed = tick_hz != proc.tick_hz
            proc.tick_hz = tick_hz
            proc.tick_source = "hello"
            if changed and any(trk.revolutions for trk in proc.revs.values()):
                self._restarted(out, proc, None)
        return out

    def poll(self, host_time_s: float) -> list[CycleFrame]:
        """Close every cycle whose deadline (host clock, s) has passed."""
        out: list[CycleFrame] = []
        if host_time_s < self._next_due:
            return out
        for obj in self._objects:
            out += obj.poll(host_time_s)
        self._next_due = min(obj.next_due for obj in self._objects)
        return out

    # ------------------------------------------------------------------ hot path
    def _feed(
        self, out: list[CycleFrame], p: int, ch: int, tx: int, rev: int, t_sync: int,
        dt1: int, dt2: int, period: int, flags: int, quality: int, host: float,
    ) -> None:  # fmt: skip
        stats = self._stats
        stats.sweeps_in += 1
        route = self._routes.get((p << 8) | ch)
        if route is None:
            self._unknown(p)
            return
        obj, r, proc, al = route
        if proc.unlocked:
            stats.unlocked_discards += 1
            return
        trk = proc.revs.get(tx)
        if trk is None:
            trk = proc.revs[tx] = RevolutionTracker()
        trk.sweeps += 1
        tick_hz = proc.tick_hz
        t = t_sync / tick_hz
        # Most sweeps repeat the revolution another channel of this processor just reported.
        if rev != trk.last_revolution:
            status = trk.observe(rev, t_sync, period)
            if status == RESTARTED:
                self._restarted(out, proc, trk)
            if status != OLD and self._sync.involves(p):
                self._sync.on_strobe(p, tx, t, trk.period_ticks / tick_hz, host)
        if al is None:
            scale = 1.0 / tick_hz
        elif al.usable:
            t = al.rate * t + al.intercept
            scale = al.rate / tick_hz
        else:
            stats.unsynced_discards += 1
            return
        period_s = (period or trk.period_ticks) * scale
        row = (r, tx, t, dt1, dt2, scale, period_s, flags, quality, trk.change_rms)
        obj.add(out, r, tx, t, period_s, row, t_sync, host)
        if obj.next_due < self._next_due:
            self._next_due = obj.next_due

    def _restarted(
        self, out: list[CycleFrame], proc: _Processor, current: RevolutionTracker | None
    ) -> None:
        """`proc`'s ticks jumped back (a restart): its strobe history, clock fits and the
        cycle grids it is the reference of are void."""
        self._stats.processor_restarts += 1
        for trk in proc.revs.values():
            if trk is not current:  # it holds the first strobe after the restart
                trk.forget()
        if self._sync.involves(proc.id):
            self._sync.restarted(proc.id)
        for obj in self._objects:
            if obj.reference_processor == proc.id:
                out += obj.reset()

    def _unknown(self, p: int) -> None:
        counts = self._stats.unknown_receivers
        if p in counts or len(counts) < self._cfg.max_unknown_processors:
            counts[p] = counts.get(p, 0) + 1
        else:
            self._stats.unknown_receivers_pooled += 1

    # ------------------------------------------------------------------ health
    def open_cycles(self) -> dict[str, int]:
        """Cycles held per object or point (bounded by `max_open_cycles`)."""
        return {obj.name: obj.n_open for obj in self._objects}

    @property
    def sweeps_in(self) -> int:
        """SWEEPs fed so far (the `stats` counter, without the snapshot's copy)."""
        return self._stats.sweeps_in

    @property
    def stats(self) -> AssemblerStats:
        """A snapshot of the counters (safe to keep; later feeding does not change it)."""
        snap = copy.deepcopy(self._stats)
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
        return snap
