"""An independent sweep schedule for the assembler tests, and checks of the schedule itself.

Truth is analytic: transmitter k's n-th strobe happens at true time
phase_k + n / rate_k; processor p reads true time t as
round(((1 + drift_p) * t + offset_p) * tick_hz_p) ticks. A sweep reaches the host
when its revolution is over plus a latency. Nothing here uses the assembler.
"""

from __future__ import annotations

import math
import random
from dataclasses import dataclass, field

from wmps_acq.protocol.messages import Sweep

MASK32 = 0xFFFF_FFFF


@dataclass(frozen=True)
class Clock:
    """A processor timer: ticks = round(((1 + drift) * t_true + offset_s) * tick_hz)."""

    offset_s: float = 0.0
    drift: float = 0.0
    tick_hz: float = 1e8

    def ticks(self, t_true: float) -> int:
        return round(((1.0 + self.drift) * t_true + self.offset_s) * self.tick_hz)

    def true_time(self, t_s: float) -> float:
        """Processor seconds -> true seconds."""
        return (t_s - self.offset_s) / (1.0 + self.drift)


@dataclass(frozen=True)
class Arrival:
    host_s: float
    sweep: Sweep
    receiver: tuple[int, int]
    tx: int
    n: int  # revolution number of the transmitter in truth (0-based)
    strobe_true_s: float


@dataclass
class Schedule:
    """Transmitters (rate rev/s, phase s), processors (clocks), receivers and what they see."""

    rates: dict[int, float] = field(default_factory=lambda: {1: 30.0, 2: 35.0})
    phases: dict[int, float] = field(default_factory=lambda: {1: 0.0123, 2: 0.0047})
    clocks: dict[int, Clock] = field(default_factory=lambda: {1: Clock(offset_s=0.5)})
    #: receiver -> transmitters it sees
    receivers: dict[tuple[int, int], tuple[int, ...]] = field(
        default_factory=lambda: {(1, 1): (1, 2), (1, 2): (1, 2)}
    )
    #: per processor: revolution counter of truth revolution 0
    rev_start: dict[int, int] = field(default_factory=dict)
    latency_s: float = 0.002
    #: extra host latency per processor (s), e.g. a slower network path
    extra_latency_s: dict[int, float] = field(default_factory=dict)
    host_offset_s: float = 1000.0
    seed: int = 1

    def strobe(self, tx: int, n: int) -> float:
        return self.phases[tx] + n / self.rates[tx]

    def arrivals(
        self,
        duration_s: float,
        *,
        visible: dict[int, tuple[float, float]] | None = None,
        zero_period: bool = False,
    ) -> list[Arrival]:
        """Every sweep with strobe in [0, duration_s), sorted by host arrival.

        visible: tx -> (from_s, to_s) true-time window in which it is seen at all.
        """
        rng = random.Random(self.seed)
        out: list[Arrival] = []
        for (p, ch), txs in self.receivers.items():
            clock = self.clocks[p]
            for tx in txs:
                rate = self.rates[tx]
                n_max = math.ceil((duration_s - self.phases[tx]) * rate)
                for n in range(n_max):
                    t = self.strobe(tx, n)
                    if visible and tx in visible and not (visible[tx][0] <= t < visible[tx][1]):
                        continue
                    t_sync = clock.ticks(t)
                    if t_sync < 0:
                        continue  # before this clock's zero: no processor reports it
                    period = (
                        0 if n == 0 or zero_period else t_sync - clock.ticks(self.strobe(tx, n - 1))
                    )
                    full = clock.ticks(t + 1.0 / rate) - t_sync
                    dt1 = int(full * rng.uniform(0.05, 0.45))
                    dt2 = int(full * rng.uniform(0.55, 0.95))
                    rev = (self.rev_start.get(p, 1000 * p) + n) & MASK32
                    sweep = Sweep(p, ch, tx, rev, t_sync, dt1, dt2, period, 0x03, 200)
                    latency = self.latency_s + self.extra_latency_s.get(p, 0.0)
                    host = t + 1.0 / rate + latency + self.host_offset_s
                    out.append(Arrival(host, sweep, (p, ch), tx, n, t))
        out.sort(key=lambda a: (a.host_s, a.receiver, a.tx))
        return out


def test_schedule_ticks_follow_offset_and_drift() -> None:
    clock = Clock(offset_s=1.234, drift=50e-6)
    assert clock.ticks(10.0) == round((10.0 * (1 + 50e-6) + 1.234) * 1e8)
    assert abs(clock.true_time(clock.ticks(3.0) / 1e8) - 3.0) < 1e-8


def test_schedule_is_in_host_order_with_processor_periods() -> None:
    arrivals = Schedule().arrivals(0.5)
    assert [a.host_s for a in arrivals] == sorted(a.host_s for a in arrivals)
    tx1 = [a.sweep for a in arrivals if a.tx == 1 and a.receiver == (1, 1)]
    assert len(tx1) == 15  # 30 rev/s for 0.5 s
    assert tx1[0].period == 0
    assert abs(tx1[1].period - 1e8 / 30) <= 1
