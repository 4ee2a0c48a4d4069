"""The emulator: a scenario and a seed in, WSP/1 datagrams in simulated time out.

`Emulator.datagrams()` runs the scene in chunks of simulated time: for each
transmitter the revolutions that end in the chunk, the detections of every
receiver (`simulator.observe`), the processors' frames (`simulator.processor`),
then the network (latency, loss, duplication, reordering). Each processor
sends a revolution's sweeps when that revolution ends (at the next strobe),
split into datagrams of at most ``max_frames_per_datagram`` frames.

A run is a pure function of (scenario, seed): every call of `datagrams`
starts again from t = 0 with fresh generators, so the same seed gives the
same bytes. Truth (`simulator.truth.Truth`) is analytic and always available;
per-sweep truth is collected when ``keep_sweep_truth`` is set (it grows with the
run; nothing else does: a run of any length holds a few chunks' worth of state).
"""

from __future__ import annotations

import heapq
import itertools
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from functools import partial
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from simulator.observe import Observations, observe
from simulator.processor import ProcessorEmu
from simulator.scenario import Scenario
from simulator.scene import Scene, TransmitterModel
from simulator.truth import SweepTruth, Truth

#: Simulated seconds handled per vectorised step (a few revolutions per transmitter).
CHUNK_S = 0.25
#: Forgotten strobes are dropped once this many have piled up (`_Schedule.forget_before`).
FORGET_BATCH = 1024
#: Extra delay of a duplicated frame after its original (s).
DUPLICATE_DELAY_S = 1e-4
#: HEARTBEAT bit 0 is held past a clock-unlocked window for the longest revolution
#: period stretched by this many sigmas of its jitter (`unlocked_hold_s`) ...
UNLOCKED_HOLD_SIGMAS = 8.0
#: ... plus this much for the rounding of the strobe times (s).
UNLOCKED_HOLD_SLACK_S = 1e-6


def unlocked_hold_s(transmitters: Sequence[TransmitterModel]) -> float:
    """How long after a clock-unlocked window's end a processor may still send a
    revolution it timestamped inside the window: a revolution's sweeps go out at its
    next strobe, one (jittered) period after the strobe that timestamps them."""
    longest = max(
        tx.period_s * (1.0 + UNLOCKED_HOLD_SIGMAS * tx.rate_jitter) for tx in transmitters
    )
    return longest + UNLOCKED_HOLD_SLACK_S


@dataclass(frozen=True)
class Datagram:
    """What one processor puts on the wire at one host time: whole WSP/1 frames."""

    host_time_s: float
    processor_id: int
    frames: list[bytes]


@dataclass
class EmulatorStats:
    """Counters of one run, to compare with what the service reports."""

    sweeps_sent: int = 0
    frames_sent: int = 0
    frames_lost_network: int = 0
    frames_duplicated: int = 0
    frames_reordered: int = 0
    sweeps_dropped_in_processor: int = 0
    datagrams_by_processor: dict[int, int] = field(default_factory=dict)


class _Emission(NamedTuple):
    """Frames one processor emits at one time; ``make`` builds them when their turn comes."""

    time: float
    rank: int  # order among emissions at the same time: HELLO, HEARTBEAT, SWEEPs
    processor_id: int
    make: Callable[[], list[bytes]]


class _Schedule:
    """Strobe times of one transmitter by revolution number, extended on demand, with
    per-revolution jitter.

    The strobes before the ones a chunk needs are forgotten (`forget_before`): an
    emulator left running (a demo, a soak test) would otherwise keep every strobe
    since its start, ~46 MB an hour for 8 transmitters at 50 rev/s.
    """

    def __init__(self, tx: TransmitterModel, rng: np.random.Generator) -> None:
        self.tx = tx
        self.rng = rng
        self._times: list[float] = [tx.phase_s]
        self._first = 0  # the revolution number of _times[0]

    def extend(self, until: float) -> None:
        times = self._times
        while times[-1] < until:
            n = max(8, int((until - times[-1]) / self.tx.period_s) + 2)
            periods = self.tx.period_s * (1.0 + self.tx.rate_jitter * self.rng.standard_normal(n))
            times.extend((times[-1] + np.cumsum(periods)).tolist())

    def at(self, k: int) -> float:
        """Strobe ``k`` (within what `extend` made)."""
        i = k - self._first
        if i < 0:  # a negative index would silently read from the end
            raise IndexError(f"strobe {k} was forgotten (kept from {self._first} on)")
        return self._times[i]

    def span(self, k0: int, k1: int) -> list[float]:
        """Strobes ``k0`` to ``k1``, both included."""
        return self._times[k0 - self._first : k1 + 1 - self._first]

    def previous(self, k: int) -> float:
        return self.at(k - 1) if k > 0 else self.at(0) - self.tx.period_s

    def forget_before(self, k: int) -> None:
        """Strobes before ``k`` will not be asked for again (dropped in batches of
        `FORGET_BATCH`: deleting a list's head costs its length)."""
        drop = k - self._first
        if drop >= FORGET_BATCH:
            del self._times[:drop]
            self._first = k

    @property
    def retained(self) -> int:
        """Strobes held (bounded by `forget_before`'s batch plus what a chunk needs)."""
        return len(self._times)


class Emulator:
    """Deterministic emulation of a scenario; see the module docstring."""

    def __init__(
        self, scenario: Scenario, seed: int | None = None, *, keep_sweep_truth: bool = False
    ) -> None:
        self.scenario = scenario
        self.seed = scenario.seed if seed is None else seed
        self.scene = Scene(scenario)
        self.truth = Truth(self.scene)
        self.keep_sweep_truth = keep_sweep_truth
        self.stats = EmulatorStats()

    def events(self, seconds: float | None = None) -> Iterator[tuple[float, list[bytes]]]:
        """``(host_time_s, frames)`` per datagram, in host-time order."""
        for d in self.datagrams(seconds):
            yield d.host_time_s, d.frames

    def datagrams(self, seconds: float | None = None) -> Iterator[Datagram]:
        """All datagrams of a run of ``seconds`` (default: the scenario's duration)."""
        duration = self.scenario.duration_s if seconds is None else seconds
        run = _Run(self, duration)
        yield from run.iterate()


def _periodic(up: float, interval: float, first: int, start: float, end: float) -> Iterator[float]:
    """The times ``up + k interval`` (k >= first) in [start, end).

    Each time is tested as computed, ``up + k * interval``, against both bounds:
    chunks that meet at ``start`` then agree on which of them owns a time that lies
    on the boundary. (Estimating the first k as ``ceil((start - up) / interval)``
    rounds either way when the boundary is such a time: a message went missing from
    the cadence, or went out twice.)
    """
    k = max(first, int(np.floor((start - up) / interval)) - 1)
    while (t := up + k * interval) < end:
        if t >= start:
            yield t
        k += 1


class _Run:
    """One run's mutable state (processors, schedules, pending deliveries)."""

    def __init__(self, emu: Emulator, duration: float) -> None:
        self.emu = emu
        self.scene = emu.scene
        self.duration = duration
        sc = emu.scenario
        # independent streams, so that e.g. more noise does not change the packet faults
        streams = np.random.SeedSequence(emu.seed).spawn(
            2 + len(sc.transmitters) + len(sc.processors)
        )
        self.noise_rng = np.random.default_rng(streams[0])
        self.net_rng = np.random.default_rng(streams[1])
        self.schedules = [
            _Schedule(tx, np.random.default_rng(streams[2 + i]))
            for i, tx in enumerate(self.scene.transmitters)
        ]
        rx = self.scene.receivers
        hold = unlocked_hold_s(self.scene.transmitters)
        self.processors = {
            p.id: ProcessorEmu(
                p,
                p.channels or int(np.count_nonzero(rx.processor == p.id)),
                np.random.default_rng(streams[2 + len(sc.transmitters) + i]),
                unlocked_hold_s=hold,
            )
            for i, p in enumerate(sc.processors)
        }
        self.next_rev = [0] * len(self.schedules)
        self.pending: list[tuple[float, int, int, bytes]] = []  # (time, processor, order, frame)
        self.order = 0
        emu.stats = EmulatorStats()
        emu.truth.clear_sweeps()

    def iterate(self) -> Iterator[Datagram]:
        start = 0.0
        while start < self.duration:
            end = min(start + CHUNK_S, self.duration)
            self._chunk(start, end)
            yield from self._release(end if end < self.duration else np.inf)
            start = end

    # -- emission -----------------------------------------------------------
    def _chunk(self, start: float, end: float) -> None:
        emissions: list[_Emission] = []
        for proc in self.processors.values():
            emissions.extend(self._housekeeping(proc, start, end))
        for i, sched in enumerate(self.schedules):
            emissions.extend(self._revolutions(i, sched, start, end))
        # frames get their sequence numbers (and processor drops their count) in time order
        emissions.sort(key=lambda e: (e.time, e.rank, e.processor_id))
        for e in emissions:
            self._send(e.time, e.processor_id, e.make())

    @staticmethod
    def _housekeeping(proc: ProcessorEmu, start: float, end: float) -> list[_Emission]:
        """Restarts, HELLOs (at start-up, then every interval), HEARTBEATs in [start, end)."""
        sp = proc.spec
        out = []
        bounds = [*proc.starts, np.inf]
        for n, (up, down) in enumerate(itertools.pairwise(bounds)):
            if up >= end or down <= start:
                continue
            if n > 0 and start <= up:
                out.append(_Emission(up, -1, proc.id, partial(proc.restart, up)))
            schedule = (
                (sp.hello_interval_s, 0, proc.hello),
                (sp.heartbeat_interval_s, 1, proc.heartbeat),
            )
            for interval, rank, message in schedule:
                for t in _periodic(up, interval, rank, start, min(end, down)):
                    out.append(_Emission(t, rank, proc.id, partial(message, t)))
        return out

    def _revolutions(self, i: int, sched: _Schedule, start: float, end: float) -> list[_Emission]:
        """Sweep emissions of the revolutions of transmitter i that end in [start, end)."""
        sched.extend(end + sched.tx.period_s)
        k0 = self.next_rev[i]
        sched.forget_before(max(k0 - 1, 0))  # this chunk's first revolution needs k0 - 1
        k1 = k0
        while sched.at(k1 + 1) < end:
            k1 += 1
        self.next_rev[i] = k1
        if k1 == k0:
            return []
        revs = np.arange(k0, k1)
        strobes = np.array(sched.span(k0, k1))
        rx = self.scene.receivers
        booted = {pid for pid, p in self.processors.items() if p.spec.boot_s <= strobes[-2]}
        rows = np.flatnonzero(np.isin(rx.processor, list(booted)))
        if len(rows) == 0:
            return []
        obs = observe(
            self.scene,
            sched.tx,
            revs,
            strobes[:-1],
            np.diff(strobes),
            rows,
            self.emu.scenario.noise,
            self.noise_rng,
        )
        if self.emu.keep_sweep_truth:
            self.emu.truth.add_sweeps(SweepTruth.of(obs, self.scene, sched.tx.id))
        out: list[_Emission] = []
        proc_of_pair = rx.processor[obs.rows]
        for j, k in enumerate(revs.tolist()):
            block = np.arange(j * len(rows), (j + 1) * len(rows))
            for pid in np.unique(proc_of_pair[block]).tolist():
                proc = self.processors[pid]
                running = proc.start_index(float(strobes[j]))
                if running < 0 or running != proc.start_index(float(strobes[j + 1])):
                    continue  # not yet started, or restarted during the revolution: lost
                pairs = block[proc_of_pair[block] == pid]
                pairs = pairs[np.argsort(rx.channel[obs.rows[pairs]], kind="stable")]
                make = partial(self._sweep_frames, proc, sched, k, float(strobes[j]), obs, pairs)
                out.append(_Emission(float(strobes[j + 1]), 2, pid, make))
        return out

    def _sweep_frames(
        self,
        proc: ProcessorEmu,
        sched: _Schedule,
        k: int,
        t_strobe: float,
        obs: Observations,
        pairs: NDArray[np.intp],
    ) -> list[bytes]:
        before = proc.dropped
        channels = self.scene.receivers.channel[obs.rows[pairs]]
        empty = self.emu.scenario.network.empty_sweeps
        frames = proc.sweeps(
            sched.tx.id, k, t_strobe, sched.previous(k), obs, pairs, channels, empty
        )
        self.emu.stats.sweeps_dropped_in_processor += proc.dropped - before
        self.emu.stats.sweeps_sent += len(frames)
        return frames

    # -- network ------------------------------------------------------------
    def _send(self, t: float, pid: int, frames: list[bytes]) -> None:
        net = self.emu.scenario.network
        stats = self.emu.stats
        base = t + net.latency_s
        n = len(frames)
        r = self.net_rng.random((n, 3))
        for f, (u_drop, u_dup, u_re) in zip(frames, r, strict=True):
            stats.frames_sent += 1
            if u_drop < net.drop_probability:
                stats.frames_lost_network += 1
                continue
            when = base
            if u_re < net.reorder_probability:
                when += net.reorder_delay_s
                stats.frames_reordered += 1
            self._push(when, pid, f)
            if u_dup < net.duplicate_probability:
                stats.frames_duplicated += 1
                self._push(when + DUPLICATE_DELAY_S, pid, f)

    def _push(self, when: float, pid: int, frame: bytes) -> None:
        heapq.heappush(self.pending, (when, pid, self.order, frame))
        self.order += 1

    def _release(self, until: float) -> Iterator[Datagram]:
        """Datagrams of the pending frames delivered before ``until``.

        Safe because every later emission happens at or after the chunk end.
        """
        limit = self.emu.scenario.network.max_frames_per_datagram
        current: Datagram | None = None
        while self.pending and self.pending[0][0] < until:
            when, pid, _, frame = heapq.heappop(self.pending)
            if current is not None and (
                current.host_time_s != when
                or current.processor_id != pid
                or len(current.frames) >= limit
            ):
                yield current
                current = None
            if current is None:
                current = Datagram(when, pid, [])
                counts = self.emu.stats.datagrams_by_processor
                counts[pid] = counts.get(pid, 0) + 1
            current.frames.append(frame)
        if current is not None:
            yield current
