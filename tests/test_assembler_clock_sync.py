"""Clock alignment of a second processor through shared strobes (emulated offset and drift)."""

from __future__ import annotations

import random
import tracemalloc
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tests.test_assembler_cycles import check_partition, keys, run
from tests.test_assembler_schedule import Clock, Schedule
from wmps_acq.assembler import AssemblerConfig, ClockSyncState, FrameAssembler
from wmps_acq.assembler.clock_sync import LinearClockFit

CLOCKS = {1: Clock(offset_s=0.5), 2: Clock(offset_s=0.5 + 1.234, drift=50e-6)}
RECEIVERS = {(1, 1): (1, 2), (2, 1): (1, 2), (1, 2): (1, 2), (2, 2): (1, 2)}
OBJECT = [(1, 1), (2, 1), (1, 2), (2, 2)]


def two_processor_schedule(**kw: object) -> Schedule:
    return Schedule(clocks=dict(CLOCKS), receivers=dict(RECEIVERS), **kw)  # type: ignore[arg-type]


def truth_to_ref(t2_s: float) -> float:
    """Processor 2 seconds -> processor 1 seconds, from the emulated clocks."""
    return CLOCKS[1].offset_s + CLOCKS[2].true_time(t2_s)


def mapped(state: ClockSyncState, t2_s: float) -> float:
    return t2_s + state.offset_s + state.drift_ppm * 1e-6 * (t2_s - state.at_s)


def test_linear_fit_recovers_offset_and_drift_from_noisy_pairs() -> None:
    rng = random.Random(3)
    fit = LinearClockFit()
    for i in range(2000):
        t = 5000.0 + i * 0.015
        fit.update(t, -1.234 + 37e-6 * (t - 5000.0) + rng.gauss(0.0, 5e-9))
    assert fit.drift == pytest.approx(37e-6, abs=2e-9)
    assert fit.predict(5030.0) - 5030.0 == pytest.approx(-1.234 + 37e-6 * 30.0, abs=5e-9)


# 40 ms is more than half of either period: the host clock alone would pick the wrong
# revolution; the residues of the two spin rates pick the right one.
@pytest.mark.parametrize("extra_latency", [0.0, 0.009, 0.04, -0.07])
def test_second_processor_offset_and_drift_are_recovered(extra_latency: float) -> None:
    sched = two_processor_schedule(extra_latency_s={2: extra_latency})
    arrivals = sched.arrivals(4.0)
    # A cycle's arrivals spread over the reference period plus the latency difference.
    deadline = 0.05 + 2 * abs(extra_latency)
    asm = FrameAssembler(AssemblerConfig(objects={"a": OBJECT}, deadline_s=deadline))
    frames = run(asm, arrivals)
    state = asm.stats.clock_sync["2->1"]
    assert state.usable
    assert state.residual_s < 1e-6
    true_drift_ppm = (1.0 / (1.0 + 50e-6) - 1.0) * 1e6
    assert state.drift_ppm == pytest.approx(true_drift_ppm, abs=0.05)
    for t_true in np.linspace(2.0, 4.0, 9):
        t2 = CLOCKS[2].ticks(float(t_true)) / 1e8
        assert abs(mapped(state, t2) - truth_to_ref(t2)) < 1e-6
    # The cycles of the two-processor object hold the right sweeps from both processors.
    check_partition(frames, sched, arrivals)
    steady = [f for f in frames if f.t_start_s > 0.5 + 1.0]
    assert len(steady) > 80
    for f in steady[:-1]:
        assert f.complete
        tx1 = sorted(f.receiver[f.transmitter == 1].tolist())
        assert tx1 == [0, 1, 2, 3]  # one revolution of tx 1 seen by all four receivers
        assert np.ptp(f.t_sync_s[f.transmitter == 1]) < 1e-6  # the same strobe on both clocks
    by_key = {(a.receiver, a.tx, a.n): a.sweep for a in arrivals}
    for f in steady:
        for i, k in enumerate(keys(f, sched)):
            s = by_key[k]
            assert f.dt1_s[i] / f.period_s[i] == pytest.approx(s.dt1 / s.period, rel=1e-12)
            if k[0][0] == 2:  # processor 2 durations on processor 1's rate
                assert f.dt2_s[i] == pytest.approx(s.dt2 / 1e8 / (1 + 50e-6), rel=1e-8)
    st = asm.stats
    assert st.unsynced_discards < 40  # only while acquiring
    assert st.sweeps_accepted + st.unsynced_discards + st.warmup_discards == len(arrivals)


def test_processor_restart_is_reacquired() -> None:
    sched = two_processor_schedule()
    first = sched.arrivals(2.0)
    restarted = two_processor_schedule(phases={1: 2.0123, 2: 2.0047})
    restarted.clocks[2] = Clock(offset_s=-2.0 + 0.01, drift=50e-6)  # ticks start over near 0
    second = [a for a in restarted.arrivals(4.0) if a.strobe_true_s >= 2.0]
    asm = FrameAssembler(AssemblerConfig(objects={"a": OBJECT}))
    frames = run(asm, first + second)
    state = asm.stats.clock_sync["2->1"]
    assert state.usable
    assert state.resets >= 1
    t2 = restarted.clocks[2].ticks(3.5) / 1e8
    assert abs(mapped(state, t2) - (0.5 + restarted.clocks[2].true_time(t2))) < 1e-6
    late = [f for f in frames if f.t_start_s > 0.5 + 3.0]
    assert late
    assert all(sorted(set(f.receiver.tolist())) == [0, 1, 2, 3] for f in late[:-1])


def test_a_single_shared_transmitter_is_aligned_through_the_host_clock() -> None:
    receivers = {(1, 1): (1, 2), (2, 1): (2,), (1, 2): (1, 2), (2, 2): (2,)}
    sched = Schedule(clocks=dict(CLOCKS), receivers=receivers, extra_latency_s={2: 0.004})
    arrivals = sched.arrivals(4.0)
    asm = FrameAssembler(AssemblerConfig(objects={"a": OBJECT}))
    frames = run(asm, arrivals)
    state = asm.stats.clock_sync["2->1"]
    assert state.usable
    t2 = CLOCKS[2].ticks(3.0) / 1e8
    assert abs(mapped(state, t2) - truth_to_ref(t2)) < 1e-6
    check_partition(frames, sched, arrivals)


def test_a_forward_clock_step_is_reacquired() -> None:
    """Processor 2's clock steps 0.5 s ahead at 2 s (a re-lock to its time reference).

    Its strobes then map 15 revolutions of transmitter 1 past every strobe processor 1
    keeps: no partner is near, which used to be taken for "not arrived yet", for good.
    Processor 2's sweeps were mapped 0.5 s ahead from then on, all dropped out of window.
    """
    before = two_processor_schedule()
    after = two_processor_schedule()
    after.clocks[2] = replace(CLOCKS[2], offset_s=CLOCKS[2].offset_s + 0.5)
    arrivals = sorted(
        [a for a in before.arrivals(4.0) if a.strobe_true_s < 2.0]
        + [a for a in after.arrivals(4.0) if a.strobe_true_s >= 2.0],
        key=lambda a: (a.host_s, a.receiver, a.tx),
    )
    asm = FrameAssembler(AssemblerConfig(objects={"a": OBJECT}))
    frames = run(asm, arrivals)
    state = asm.stats.clock_sync["2->1"]
    assert state.usable
    assert state.resets == 1
    clock2 = after.clocks[2]
    for t_true in (3.0, 3.9):
        t2 = clock2.ticks(t_true) / 1e8
        assert abs(mapped(state, t2) - (CLOCKS[1].offset_s + clock2.true_time(t2))) < 1e-6
    late = [f for f in frames if f.t_start_s > CLOCKS[1].offset_s + 3.0]
    assert len(late) > 20
    check_partition(late, after, [a for a in arrivals if a.strobe_true_s >= 3.0])
    for f in late[:-1]:
        assert sorted(f.receiver[f.transmitter == 1].tolist()) == [0, 1, 2, 3]


@pytest.mark.parametrize("processor", [1, 2])
def test_a_wild_strobe_during_single_transmitter_acquisition_costs_nothing(processor: int) -> None:
    """One CRC-valid SWEEP with t_sync 2**50 ticks ahead, 0.2 s in, while acquiring.

    Its host-clock lag (host - t_sync, 130 days negative) was the processor's minimum
    for 2 s: the host clock picked an offset days off, and as no strobe was ever near
    it, no pair was ever rejected: processor 2 was never aligned, all its sweeps lost.
    """
    receivers = {(1, 1): (1, 2), (2, 1): (2,), (1, 2): (1, 2), (2, 2): (2,)}
    sched = Schedule(clocks=dict(CLOCKS), receivers=receivers)
    arrivals = sched.arrivals(3.0)
    i = next(i for i, a in enumerate(arrivals) if a.host_s > sched.host_offset_s + 0.2
             and a.receiver[0] == processor)  # fmt: skip
    a = arrivals[i]
    wild = replace(a.sweep, revolution=a.sweep.revolution + 1000, t_sync=a.sweep.t_sync + 2**50)
    clean = FrameAssembler(AssemblerConfig(objects={"a": OBJECT}))
    run(clean, arrivals)
    arrivals.insert(i + 1, replace(a, sweep=wild))
    asm = FrameAssembler(AssemblerConfig(objects={"a": OBJECT}))
    run(asm, arrivals)
    state = asm.stats.clock_sync["2->1"]
    assert state.usable
    assert state.resets == 0
    t2 = CLOCKS[2].ticks(2.9) / 1e8
    assert abs(mapped(state, t2) - truth_to_ref(t2)) < 1e-6
    # acquisition costs no more than without the wild strobe (the strobes it pairs differ)
    assert asm.stats.unsynced_discards <= clean.stats.unsynced_discards
    assert asm.stats.sweeps_accepted >= clean.stats.sweeps_accepted


def test_a_one_tick_period_field_during_acquisition_costs_a_revolution_at_most() -> None:
    """One CRC-valid SWEEP of the reference processor whose period field is 1 tick.

    Acquisition weighed every offset candidate within 0.1 s of the host clock's, one per
    period: 2e7 of them for that sweep and each strobe after it while its residue was
    kept, which held the event loop for minutes and took ~800 MB. Now that residue is
    not weighed, and acquisition waits for the next strobe of the transmitter.
    """
    sched = two_processor_schedule()
    arrivals = sched.arrivals(1.5)
    i = next(i for i, a in enumerate(arrivals) if a.sweep.processor_id == 1 and a.tx == 1)
    clean = FrameAssembler(AssemblerConfig(objects={"a": OBJECT}))
    run(clean, arrivals)
    arrivals[i] = replace(arrivals[i], sweep=replace(arrivals[i].sweep, period=1))
    asm = FrameAssembler(AssemblerConfig(objects={"a": OBJECT}))
    tracemalloc.start()
    try:
        run(asm, arrivals)
        peak_bytes = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak_bytes < 16 << 20  # 0.1 MB here; the candidates took ~800 MB
    state = asm.stats.clock_sync["2->1"]
    assert state.usable
    t2 = CLOCKS[2].ticks(1.4) / 1e8
    assert abs(mapped(state, t2) - truth_to_ref(t2)) < 1e-6
    assert asm.stats.sweeps_accepted >= clean.stats.sweeps_accepted - len(OBJECT)


@pytest.mark.parametrize(("rates", "extra_latency"), [((25.0, 55.0), 0.0), ((30.0, 55.0), 0.004)])
def test_a_single_shared_transmitter_is_aligned_when_the_reference_also_sees_a_faster_one(
    rates: tuple[float, float], extra_latency: float
) -> None:
    """Processor 2 shares only transmitter 1 with processor 1, which also sees a faster one.

    A revolution's sweeps go out when it ends, so host arrival - strobe is that
    transmitter's period plus the latency. Taken over all of a processor's transmitters,
    the host-clock estimate was off by the difference of their fastest periods (25 rev/s
    against 55: 22 ms, more than half of the shared 40 ms): processor 2 was aligned one
    revolution off, for good (every later pair agrees with it), its sweeps 40 ms off.
    """
    receivers = {(1, 1): (1, 2), (2, 1): (1,), (1, 2): (1, 2), (2, 2): (1,)}
    sched = Schedule(
        rates=dict(zip((1, 2), rates, strict=True)),
        clocks=dict(CLOCKS),
        receivers=receivers,
        extra_latency_s={2: extra_latency},
    )
    arrivals = sched.arrivals(3.0)
    asm = FrameAssembler(AssemblerConfig(objects={"a": OBJECT}))
    frames = run(asm, arrivals)
    state = asm.stats.clock_sync["2->1"]
    assert state.usable
    for t_true in (2.0, 2.9):
        t2 = CLOCKS[2].ticks(t_true) / 1e8
        assert abs(mapped(state, t2) - truth_to_ref(t2)) < 1e-6
    check_partition(frames, sched, arrivals)
    steady = [f for f in frames if f.t_start_s > 0.5 + 1.5][:-1]
    assert steady
    for f in steady:  # one revolution of tx 1 on both processors, the same strobe
        assert sorted(f.receiver[f.transmitter == 1].tolist()) == [0, 1, 2, 3]
        assert np.ptp(f.t_sync_s[f.transmitter == 1]) < 1e-6


@pytest.mark.parametrize("shared", [(1,), (1, 2)])
def test_alignment_when_the_reference_reports_every_other_revolution(
    shared: tuple[int, ...],
) -> None:
    """Processor 1's sweeps of transmitter 1 arrive for even revolutions only (a lossy link).

    The processors still measure the period (SWEEP's field). Its strobe intervals are
    two periods: taken as the period, they made the candidate offsets two periods apart,
    so with one shared transmitter the host clock chose one a revolution off (33 ms),
    which every later pair agrees with; with two, mismatched pairs a period apart
    passed the half-period test and were counted as rejections.
    """
    receivers = {(1, 1): (1, 2), (2, 1): shared, (1, 2): (1, 2), (2, 2): shared}
    sched = Schedule(clocks=dict(CLOCKS), receivers=receivers)
    arrivals = [
        a for a in sched.arrivals(3.0) if not (a.receiver[0] == 1 and a.tx == 1 and a.n % 2)
    ]
    asm = FrameAssembler(AssemblerConfig(objects={"a": OBJECT}))
    frames = run(asm, arrivals)
    state = asm.stats.clock_sync["2->1"]
    assert state.usable
    assert (state.rejected_pairs, state.resets) == (0, 0)
    for t_true in (2.0, 2.9):
        t2 = CLOCKS[2].ticks(t_true) / 1e8
        assert abs(mapped(state, t2) - truth_to_ref(t2)) < 1e-6
    check_partition(frames, sched, arrivals)


@settings(max_examples=10, deadline=None)
@given(
    offset=st.floats(-50.0, 50.0),
    drift_ppm=st.floats(-100.0, 100.0),
    latency=st.floats(-0.08, 0.08),
)
def test_alignment_for_any_offset_drift_and_latency_difference(
    offset: float, drift_ppm: float, latency: float
) -> None:
    clock2 = Clock(offset_s=60.0 + offset, drift=drift_ppm * 1e-6)
    sched = Schedule(
        clocks={1: CLOCKS[1], 2: clock2},
        receivers=dict(RECEIVERS),
        extra_latency_s={2: latency},
    )
    arrivals = sched.arrivals(3.0)
    asm = FrameAssembler(AssemblerConfig(objects={"a": OBJECT}, deadline_s=0.25))
    frames = run(asm, arrivals)
    state = asm.stats.clock_sync["2->1"]
    assert state.resets == 0
    for t_true in (1.0, 2.0, 2.9):
        t2 = clock2.ticks(t_true) / 1e8
        assert abs(mapped(state, t2) - (CLOCKS[1].offset_s + clock2.true_time(t2))) < 1e-6
    check_partition(frames, sched, arrivals)
