"""Processor-level inputs: timer frequency from configuration or HELLO, invalid planes,
a restart of an object's reference processor, stats snapshots."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from tests.test_assembler_cycles import (
    OBJECTS,
    POINTS,
    RECEIVERS,
    check_partition,
    keys,
    make,
    run,
    schedule,
)
from tests.test_assembler_schedule import Clock, Schedule
from wmps_acq.assembler import AssemblerConfig, FrameAssembler
from wmps_acq.errors import ConfigError
from wmps_acq.protocol.messages import Hello


def slow_timer_schedule() -> Schedule:
    return Schedule(clocks={1: Clock(offset_s=0.5, tick_hz=5e7)}, receivers=dict(RECEIVERS))


@pytest.mark.parametrize(
    ("configured", "hello", "used", "source"),
    [({}, 50_000_000, 5e7, "hello"), ({1: 5e7}, 100_000_000, 5e7, "config")],
)
def test_timer_frequency_from_configuration_else_hello(
    configured: dict[int, float], hello: int, used: float, source: str
) -> None:
    sched = slow_timer_schedule()
    arrivals = sched.arrivals(1.0)
    asm = FrameAssembler(AssemblerConfig(objects=OBJECTS, points=POINTS, tick_hz=configured))
    asm.feed_hello(Hello(1, 0x0100, hello, 8), arrivals[0].host_s - 0.1)
    frames = run(asm, arrivals)
    check_partition(frames, sched, arrivals)  # times identify the truth revolutions (1 us)
    st = asm.stats
    assert st.tick_hz[1] == (used, source)
    assert st.tick_hz_mismatch == ({1: float(hello)} if configured else {})
    assert st.tx_period_s[1] == pytest.approx(1 / 30, rel=1e-6)
    f = next(f for f in frames if f.index == 5)
    assert np.all(f.period_s > 0.02)
    assert np.all(f.period_s < 0.034)


def test_default_timer_frequency_without_hello() -> None:
    asm = FrameAssembler(AssemblerConfig(objects=OBJECTS))
    assert asm.stats.tick_hz[1] == (1e8, "default")


def test_a_plane_delay_of_a_full_period_is_invalid_and_counted() -> None:
    sched = Schedule(receivers=dict(RECEIVERS))
    arrivals = sched.arrivals(1.0)
    bad = {id(a) for a in arrivals[100:110]}
    arrivals = [
        replace(a, sweep=replace(a.sweep, dt2=a.sweep.period)) if id(a) in bad else a
        for a in arrivals
    ]
    asm = FrameAssembler(AssemblerConfig(objects=OBJECTS, points=POINTS))
    frames = run(asm, arrivals)
    by_key = {(a.receiver, a.tx, a.n): a.sweep for a in arrivals}
    n_invalid = 0
    for f in frames:
        for i, k in enumerate(keys(f, sched)):
            s = by_key[k]
            assert f.valid1[i]
            assert bool(f.valid2[i]) == (s.dt2 < s.period)
            n_invalid += not f.valid2[i]
    assert n_invalid == asm.stats.invalid_planes == 10


def test_reference_processor_restart_resumes_cycles_with_new_numbers() -> None:
    sched = Schedule(receivers=dict(RECEIVERS))
    before = sched.arrivals(1.5)
    again = Schedule(receivers=dict(RECEIVERS), clocks={1: Clock(offset_s=-1.49)})
    after = [a for a in again.arrivals(4.0) if a.strobe_true_s >= 1.5]
    asm = FrameAssembler(AssemblerConfig(objects=OBJECTS, points=POINTS))
    frames = run(asm, before + after)
    a_frames = [f for f in frames if f.object == "a"]
    idx = [f.index for f in a_frames]
    assert idx == sorted(set(idx))  # numbering never goes back
    resumed = [f for f in a_frames if f.index > 30 and f.t_start_s < 1.5]
    # one revolution fewer than a restart taken at its first strobe: that one is doubted
    # until the next goes on from it (a lone bad t_sync must not restart anything)
    assert len(resumed) >= 40
    assert all(f.complete for f in resumed[3:-1])
    check_partition(resumed, again, after)
    assert asm.stats.grid_resets >= 1
    assert asm.stats.processor_restarts == 1


def test_stats_are_a_snapshot_and_config_errors_are_clear() -> None:
    sched = Schedule(receivers=dict(RECEIVERS))
    arrivals = sched.arrivals(0.5)
    asm = FrameAssembler(AssemblerConfig(objects=OBJECTS))
    run(asm, arrivals[:50])
    snap = asm.stats
    run(asm, arrivals[50:])
    assert snap.sweeps_in == 50
    assert asm.stats.sweeps_in == len(arrivals)
    with pytest.raises(ConfigError, match="used twice"):
        FrameAssembler(AssemblerConfig(objects={"a": [(1, 1)], "b": [(1, 1)]}))
    with pytest.raises(ConfigError, match="no receivers"):
        FrameAssembler(AssemblerConfig(objects={"a": []}))


def test_feed_messages_equals_feeding_one_message_at_a_time() -> None:
    """The batched entry point is the per-message one: same cycles, same counters."""


    sched = schedule()
    arrivals = sched.arrivals(1.0)
    hello = Hello(processor_id=1, firmware=1, tick_hz=100_000_000, channels=4)
    one, batched = make(), make()
    frames_one = one.feed_hello(hello, 0.0)
    frames_batched = batched.feed_messages([hello], 0.0)
    for k in range(0, len(arrivals), 5):  # groups of five as one arrival each
        group = arrivals[k : k + 5]
        host = group[0].host_s
        frames_one += one.poll(host)
        frames_batched += batched.poll(host)
        for a in group:
            frames_one += one.feed_sweep(a.sweep, host)
        frames_batched += batched.feed_messages([a.sweep for a in group], host)
    assert batched.sweeps_in == one.sweeps_in == len(arrivals)
    assert [(f.object, f.index, f.n_sweeps) for f in frames_batched] == [
        (f.object, f.index, f.n_sweeps) for f in frames_one
    ]
    for fa, fb in zip(frames_batched, frames_one, strict=True):
        np.testing.assert_array_equal(fa.t_sync_s, fb.t_sync_s)
    assert batched.stats == one.stats
