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
from dataclasses import dataclass, field

from wmps_acq.assembler.clock_sync import ClockAligner, ClockSync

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
