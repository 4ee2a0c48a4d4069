"""Clock alignment through outages, clock steps and ambiguous strobe patterns.

A small deterministic strobe generator (true time -> each processor's clock and the host's
arrival) feeds `ClockSync` directly where long outages would make a sweep-level run slow;
the sweep-level tests use the assembler schedule. Every assertion is against the true
offset or the true revolution.
"""

from __future__ import annotations

import heapq
import math
from collections.abc import Iterator
from dataclasses import dataclass, field, replace

import pytest

from tests.test_assembler_clock_sync import CLOCKS, OBJECT, mapped, two_processor_schedule
from tests.test_assembler_cycles import check_partition, run
from tests.test_assembler_schedule import Arrival, Schedule
from wmps_acq.assembler import AssemblerConfig, CycleFrame, FrameAssembler
from wmps_acq.assembler.clock_sync import ClockAligner, ClockSync
from wmps_acq.protocol.messages import Heartbeat, HeartbeatStatus

HOST_OFFSET_S = 5000.0


@dataclass(frozen=True)
class ProcClock:
    """Processor seconds = offset_s + (1 + drift) * true seconds."""

    offset_s: float
    drift: float
    latency_s: float = 0.002

    def at(self, t_true: float) -> float:
        return self.offset_s + (1.0 + self.drift) * t_true


@dataclass
class Strobes:
    """Transmitters (rate rev/s, phase s) seen by processors 1 (reference) and 2."""

    clocks: dict[int, ProcClock]
    rates: dict[int, float] = field(default_factory=lambda: {1: 30.0, 2: 35.0})
    phases: dict[int, float] = field(default_factory=lambda: {1: 0.0123, 2: 0.0047})
    #: processor -> true-time windows [a, b) in which it reports nothing
    silent: dict[int, list[tuple[float, float]]] = field(default_factory=dict)

    def events(self, t_end: float) -> Iterator[tuple[float, int, int, float, float]]:
        """(host s, processor, transmitter, processor s, period on it) in host order; a
        revolution's sweeps leave when it ends, after the processor's latency."""
        streams = [self._stream(p, tx, t_end) for p in self.clocks for tx in self.rates]
        yield from heapq.merge(*streams)

    def _stream(
        self, p: int, tx: int, t_end: float
    ) -> Iterator[tuple[float, int, int, float, float]]:
        clock, period = self.clocks[p], 1.0 / self.rates[tx]
        for n in range(math.ceil((t_end - self.phases[tx]) * self.rates[tx])):
            t = self.phases[tx] + n * period
            if any(a <= t < b for a, b in self.silent.get(p, ())):
                continue
            host = HOST_OFFSET_S + t + period + clock.latency_s
            yield host, p, tx, clock.at(t), period * (1.0 + clock.drift)

    def map_error(self, al: ClockAligner, t_true: float) -> float:
        """|aligner's map - truth| for processor 2's seconds at true time t_true."""
        mapped_s = al.rate * self.clocks[2].at(t_true) + al.intercept
        return abs(mapped_s - self.clocks[1].at(t_true))


def _feed(
    sync: ClockSync, strobes: Strobes, t_end: float, every_s: float = 1.0
) -> list[tuple[float, bool, int, float]]:
    """Feed every strobe; sample (true s, usable, resets, map error) every `every_s`."""
    al = sync.aligners[(2, 1)]
    samples: list[tuple[float, bool, int, float]] = []
    next_sample = every_s
    for host, p, tx, t, period in strobes.events(t_end):
        sync.on_strobe(p, tx, t, period, host)
        t_true = host - HOST_OFFSET_S
        if t_true >= next_sample:
            next_sample += every_s
            err = strobes.map_error(al, t_true) if al.usable else math.inf
            samples.append((t_true, al.usable, al.resets, err))
    return samples


# --- a long outage of the reference processor --------------------------------------------


def test_a_silent_reference_keeps_the_fit_past_its_stale_host_clock_lag() -> None:
    """The reference processor (150 ppm against the host) is silent for 900 s: its last
    host-clock lag is 0.135 s off by then. It used to be taken as the host-clock estimate
    still: once more than 0.1 s from the (correct) fit, every pair contradicted it, the
    fit was reset after ~670 s and processor 2's sweeps were all unsynced; acquisition then
    ran on that stale estimate and stale strobes."""
    strobes = Strobes(
        clocks={1: ProcClock(1234.5, 150e-6), 2: ProcClock(10800.0, -30e-6, latency_s=0.004)},
        silent={1: [(5.0, 905.0)]},
    )
    sync = ClockSync([(2, 1)])
    samples = _feed(sync, strobes, 915.0)
    locked = [s for s in samples if s[0] > 2.0]
    assert all(usable for _, usable, _, _ in locked)
    assert all(resets == 0 for _, _, resets, _ in locked)
    # the fit carries processor 2 (the drift fitted over 5 s, extrapolated over 900 s)
    assert max(err for _, _, _, err in locked) < 1e-5
    # and after the reference is back it is confirmed by its pairs, on the true offset
    assert all(err < 1e-7 for t, _, _, err in locked if t > 910.0)
    assert sync.aligners[(2, 1)].rejected == 0


# --- clock steps smaller than half a period ------------------------------------------------


def _stepped(
    step_s: float, at_true_s: float, duration_s: float, **kw: object
) -> tuple[Schedule, list[Arrival]]:
    """Processor 2's clock steps by `step_s` at true time `at_true_s` (kw: Schedule's)."""
    before = two_processor_schedule(**kw)
    after = two_processor_schedule(**kw)
    after.clocks[2] = replace(CLOCKS[2], offset_s=CLOCKS[2].offset_s + step_s)
    arrivals = sorted(
        [a for a in before.arrivals(duration_s) if a.strobe_true_s < at_true_s]
        + [a for a in after.arrivals(duration_s) if a.strobe_true_s >= at_true_s],
        key=lambda a: (a.host_s, a.receiver, a.tx),
    )
    return after, arrivals


def _run_with_heartbeats(
    asm: FrameAssembler, arrivals: list[Arrival], unlocked: tuple[float, float], host0: float
) -> list[CycleFrame]:
    """`run` with processor 2's HEARTBEATs every 0.1 s, its clock-unlocked bit set over the
    true-time window `unlocked` (host0: host seconds of true time 0)."""
    beats = [host0 + 0.1 * k for k in range(int((arrivals[-1].host_s - host0) / 0.1) + 1)]
    out: list[CycleFrame] = []
    i = 0
    for a in arrivals:
        while i < len(beats) and beats[i] <= a.host_s:
            t_true = beats[i] - host0
            status = HeartbeatStatus.CLOCK_UNLOCKED if unlocked[0] <= t_true < unlocked[1] else 0
            out += asm.feed_heartbeat(Heartbeat(2, 0, int(status), 0), beats[i])
            i += 1
        out += asm.poll(a.host_s)
        out += asm.feed_sweep(a.sweep, a.host_s)
    return out + asm.poll(math.inf)


def test_a_clock_step_under_half_a_period_places_no_sweep_with_the_old_map() -> None:
    """Processor 2 steps +5 ms at 2 s: every strobe still finds its partner, 5 ms off the
    fit. The aligner stayed usable through 16 rejections of one transmitter (~0.5 s), and
    processor 2's sweeps, mapped 5 ms early, went into cycles of the revolution before."""
    sched, arrivals = _stepped(0.005, 2.0, 4.0)
    asm = FrameAssembler(AssemblerConfig(objects={"a": OBJECT}))
    frames = run(asm, arrivals)
    check_partition(frames, sched, arrivals)  # every cycle one truth revolution
    state = asm.stats.clock_sync["2->1"]
    assert state.usable
    assert state.resets == 1
    t2 = sched.clocks[2].ticks(3.9) / 1e8
    assert abs(mapped(state, t2) - (CLOCKS[1].offset_s + sched.clocks[2].true_time(t2))) < 1e-6
    late = [f for f in frames if f.t_start_s > CLOCKS[1].offset_s + 3.0]
    assert len(late) > 20
    assert all(sorted(set(f.receiver.tolist())) == [0, 1, 2, 3] for f in late[:-1])


# Either processor's strobe of a revolution arriving first: where processor 2's comes
# first, its sweeps are placed before any pair could show the step.
@pytest.mark.parametrize("slower", [1, 2])
def test_a_clock_that_stepped_while_unlocked_is_confirmed_before_use(slower: int) -> None:
    """Processor 2 is unlocked over [1.5, 2.5) s and steps +12.3 ms at 2 s (under half of
    either period). Its first sweeps after the bit cleared were placed with the pre-step
    map (the fit still 'usable'), in the cycles of the wrong revolution."""
    sched, arrivals = _stepped(0.0123, 2.0, 4.0, extra_latency_s={slower: 0.003})
    asm = FrameAssembler(AssemblerConfig(objects={"a": OBJECT}))
    frames = _run_with_heartbeats(asm, arrivals, (1.5, 2.5), sched.host_offset_s)
    check_partition(frames, sched, arrivals)
    state = asm.stats.clock_sync["2->1"]
    assert state.usable
    t2 = sched.clocks[2].ticks(3.9) / 1e8
    assert abs(mapped(state, t2) - (CLOCKS[1].offset_s + sched.clocks[2].true_time(t2))) < 1e-6


def test_an_unlocked_spell_without_a_step_costs_about_a_revolution() -> None:
    """The doubt after an unlocked spell is lifted by the first pair that passes its gate."""
    sched = two_processor_schedule()
    arrivals = sched.arrivals(4.0)
    clean = FrameAssembler(AssemblerConfig(objects={"a": OBJECT}))
    run(clean, [a for a in arrivals if not 1.5 <= a.strobe_true_s < 2.5 or a.receiver[0] != 2])
    asm = FrameAssembler(AssemblerConfig(objects={"a": OBJECT}))
    frames = _run_with_heartbeats(asm, arrivals, (1.5, 2.5), sched.host_offset_s)
    check_partition(frames, sched, arrivals)
    state = asm.stats.clock_sync["2->1"]
    assert state.usable
    assert state.resets == 0
    assert state.rejected_pairs == 0
    # at most a revolution of each transmitter on processor 2's two receivers (none where
    # processor 1's strobe of it arrives first: its pair confirms the fit before the sweep)
    extra = asm.stats.unsynced_discards - clean.stats.unsynced_discards
    assert extra <= 2 * 2


# --- strobe patterns that repeat in under 0.2 s ----------------------------------------------


@pytest.mark.parametrize(
    ("rates", "latency_difference_s", "limit_s", "host_decided"),
    [
        # 40 and 50 rev/s repeat every 0.1 s: offsets 0.1 s apart fit every residue alike,
        # the host clock decides, right only for latency differences under 50 ms
        ({1: 40.0, 2: 50.0}, 0.045, 0.05, 1),
        ({1: 40.0, 2: 50.0}, -0.045, 0.05, 1),
        # 25 and 50 rev/s every 40 ms
        ({1: 25.0, 2: 50.0}, 0.015, 0.02, 1),
        # 30 and 35 rev/s every 0.2 s: unique within the +-0.1 s searched
        ({1: 30.0, 2: 35.0}, 0.07, 0.1, 0),
        # a third shared transmitter (33 rev/s) breaks the 0.1 s repeat of 40 and 50
        ({1: 40.0, 2: 50.0, 3: 33.0}, 0.06, 0.1, 0),
    ],
)
def test_acquisition_reports_the_latency_difference_it_can_resolve(
    rates: dict[int, float], latency_difference_s: float, limit_s: float, host_decided: int
) -> None:
    """The docs promised any latency difference under 0.1 s for distinct rates; where the
    shared strobes repeat sooner than 0.2 s the limit is half that repeat period (40/50
    rev/s and 60 ms locked 0.1 s off), and the aligner now says which limit its lock has."""
    base = 0.01
    strobes = Strobes(
        clocks={
            1: ProcClock(1234.5, 12e-6, latency_s=base + max(0.0, -latency_difference_s)),
            2: ProcClock(10800.0, 50e-6, latency_s=base + max(0.0, latency_difference_s)),
        },
        rates=rates,
        phases={tx: 0.0123 + 0.0071 * tx for tx in rates},
    )
    sync = ClockSync([(2, 1)])
    samples = _feed(sync, strobes, 4.0)
    al = sync.aligners[(2, 1)]
    assert al.usable
    assert al.resets == 0
    assert all(err < 1e-7 for t, usable, _, err in samples if usable and t > 1.0)
    assert al.latency_limit_s == pytest.approx(limit_s, rel=1e-4)
    assert al.host_decided == host_decided
