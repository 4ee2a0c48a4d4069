"""The transmitters' period jitter, measured from the strobes: against known jitter.

A scan angle divides by the period of the revolution before (WSP/1 section 1),
so what matters is how much the period changes from one revolution to the next;
`RevolutionTracker` measures it and the health report carries it per
transmitter, so that ``[solver] period_jitter_ppm`` can be checked against the
transmitters (and is, by `PeriodJitterCheck`).
"""

from __future__ import annotations

import numpy as np
import pytest

from simulator.emulator import Emulator
from simulator.scenario import Scenario
from tests.service_harness import offline_pipeline
from tests.tracking_scenes import moves, scenario
from wmps_acq.assembler.periods import JITTER_MIN_SAMPLES, NEW, RevolutionTracker
from wmps_acq.demo.run import demo_config
from wmps_acq.service.health import PeriodJitterCheck

TICK_HZ = 1e8


def _strobes(
    tracker: RevolutionTracker, jitter: float, n: int, rng: np.random.Generator, **faults: int
) -> None:
    """``n`` revolutions of a 50 rev/s transmitter whose periods jitter by ``jitter``
    (relative, white), reported with their period; at ``missed`` revolutions the processor
    sees no strobe (it counts on from the next, which reports a doubled period), ``gap``
    revolutions in the middle are not reported at all (the counter jumps)."""
    t, revolution = 0, 0
    missed = set(rng.choice(np.arange(10, n), faults.get("missed", 0), replace=False).tolist())
    for k in range(n):
        period = round(TICK_HZ / 50.0 * (1.0 + jitter * rng.standard_normal()))
        t += period
        if k in missed:
            continue
        revolution += 1
        if k == n // 2 and faults.get("gap"):
            revolution += faults["gap"]
        reported = t - tracker.last_ticks if tracker.last_ticks >= 0 else 0
        tracker.observe(revolution, t, reported)


@pytest.mark.parametrize("jitter_ppm", [0.0, 3.0, 20.0])
def test_the_measured_jitter_is_the_transmitters(jitter_ppm: float) -> None:
    rng = np.random.default_rng(int(jitter_ppm))
    tracker = RevolutionTracker()
    _strobes(tracker, jitter_ppm * 1e-6, JITTER_MIN_SAMPLES, rng)
    too_early = tracker.jitter_ppm  # not yet: one change fewer than revolutions
    assert too_early is None
    for n in (JITTER_MIN_SAMPLES + 1, JITTER_MIN_SAMPLES + 2):  # either side of the bound
        fresh = RevolutionTracker()
        _strobes(fresh, jitter_ppm * 1e-6, n, np.random.default_rng(1))
        assert fresh.jitter_samples == n - 2  # the first two strobes give no change
        assert (fresh.jitter_ppm is not None) == (n - 2 >= JITTER_MIN_SAMPLES)
    _strobes(tracker, jitter_ppm * 1e-6, 3000, rng)
    measured = tracker.jitter_ppm
    assert measured is not None
    # the exponential mean's ~200-revolution memory: +-10 %; the 10 ns ticks round the
    # 20 ms periods (up to 0.14 ppm of jitter in quadrature)
    assert abs(measured - jitter_ppm) <= 0.15 * jitter_ppm + 0.2


def test_missed_strobes_and_a_gap_are_not_jitter() -> None:
    rng = np.random.default_rng(4)
    clean, faulty = RevolutionTracker(), RevolutionTracker()
    _strobes(clean, 2e-6, 3000, np.random.default_rng(4))
    _strobes(faulty, 2e-6, 3000, rng, missed=20, gap=7)
    assert clean.jitter_ppm is not None
    assert faulty.jitter_ppm is not None
    assert faulty.jitter_ppm == pytest.approx(clean.jitter_ppm, rel=0.15)


def test_without_a_period_field_the_period_is_the_interval_of_two_consecutive_strobes() -> None:
    """SWEEP's period 0 (not measured by the processor): the first strobe gives no period
    (there is no strobe before it: -1, not tick 0), the next one's interval does. A
    restart (`forget`) starts the timing over the same way, the counts stay."""
    period = 2_000_000
    tracker = RevolutionTracker()
    assert tracker.last_ticks == -1
    for start in (5_000_000_123, 1_000):  # the boot, then the restart's ticks near 0
        assert tracker.observe(0, start, 0.0) == NEW
        assert (tracker.last_ticks, tracker.period_ticks) == (start, 0.0)
        assert tracker.observe(1, start + period, 0.0) == NEW
        assert tracker.period_ticks == period
        tracker.forget()
        assert (tracker.last_ticks, tracker.period_ticks) == (-1, 0.0)
    assert tracker.revolutions == 4


def test_the_health_report_carries_each_transmitters_jitter() -> None:
    """Through the emulator and the service's decoding and assembler: transmitter 1
    jitters by 6 ppm, transmitter 2 not at all; each is measured as such."""
    sc = scenario(moves(0.0), 6.0)
    data = sc.model_dump()
    for tx, jitter in zip(data["transmitters"], (6e-6, 0.0), strict=True):
        tx["rate_jitter"] = jitter
    sc = Scenario.model_validate(data)
    pipeline, _, _ = offline_pipeline(
        demo_config(sc, ("127.0.0.1", 1883), 5005), list(Emulator(sc).datagrams(sc.duration_s))
    )
    measured = pipeline.assembler.stats.tx_period_jitter_ppm
    ids = [t.id for t in sc.transmitters]
    assert set(measured) == set(ids)
    assert measured[ids[0]] == pytest.approx(6.0, rel=0.25)
    assert measured[ids[1]] < 0.5  # the 10 ns ticks only


def test_an_understated_jitter_is_warned_about_once_per_transmitter() -> None:
    check = PeriodJitterCheck(configured_ppm=2.0)
    assert check.check({1: 2.9, 2: 0.1}) == []  # within 1.5x + 0.5 ppm
    warnings = check.check({1: 6.0, 2: 0.1, 3: 3.6})
    assert [w.split(":")[0] for w in warnings] == ["transmitter 1", "transmitter 3"]
    assert "period_jitter_ppm to about 6.0" in warnings[0]
    assert check.check({1: 7.0, 3: 3.6}) == []  # once
    assert PeriodJitterCheck(configured_ppm=0.0).check({1: 0.4}) == []
