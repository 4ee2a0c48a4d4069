"""The assembler feeds each processor's host-clock fit from its HEARTBEATs and gives every
frame its reference processor's mapping (`CycleFrame.host_clock`).

Heartbeats arrive a fixed 0.5 ms after emission here, so a frame's mapping must put its
instant 0.5 ms after the host time at which the schedule's true clock reached it: to 1 us
once the heartbeats span 10 s (drift fitted), and to the drift times the time since the
newest heartbeat before (offset only). The fit's accuracy under random delays is
tests/test_host_clock.py's subject.
"""

from __future__ import annotations

import math
import pickle
from dataclasses import dataclass

from tests.test_assembler_cycles import OBJECTS, POINTS, RECEIVERS
from tests.test_assembler_schedule import Arrival, Clock, Schedule
from wmps_acq.assembler import AssemblerConfig, CycleFrame, FrameAssembler
from wmps_acq.assembler.host_clock import MIN_SAMPLES
from wmps_acq.protocol.messages import Heartbeat, Hello, Message

HB_DELAY_S = 0.5e-3
CLOCK = Clock(offset_s=0.5, drift=40e-6)


@dataclass(frozen=True)
class _Beat:
    host_s: float
    heartbeat: Heartbeat


def _beats(
    clock: Clock, host_offset_s: float, t0: float, t1: float, status: int = 0
) -> list[_Beat]:
    """A heartbeat each true second in [t0, t1), received HB_DELAY_S after it was sent."""
    return [
        _Beat(t + host_offset_s + HB_DELAY_S, Heartbeat(1, clock.ticks(t), status, 0))
        for t in range(math.ceil(t0), math.ceil(t1))
    ]


def _run(asm: FrameAssembler, events: list[Arrival | _Beat]) -> list[CycleFrame]:
    out: list[CycleFrame] = []
    for e in sorted(events, key=lambda e: e.host_s):
        out += asm.poll(e.host_s)
        if isinstance(e, _Beat):
            out += asm.feed_heartbeat(e.heartbeat, e.host_s)
        else:
            out += asm.feed_sweep(e.sweep, e.host_s)
    return out + asm.poll(math.inf)


def _lateness_s(frame: CycleFrame, clock: Clock, host_offset_s: float) -> float:
    """How much later than the truth the frame's mapping puts its start."""
    assert frame.host_clock is not None
    a, b = frame.host_clock
    return a + b * frame.t_start_s - (clock.true_time(frame.t_start_s) + host_offset_s)


def _check_lateness(frame: CycleFrame, clock: Clock, host_offset_s: float, fitted: bool) -> None:
    """`_lateness_s` is the heartbeats' delay: to 1 us with drift ``fitted``, else to the
    drift over the 1.1 s a frame may be from the newest heartbeat."""
    tolerance = 1e-6 if fitted else 1e-6 + clock.drift * 1.1
    assert abs(_lateness_s(frame, clock, host_offset_s) - HB_DELAY_S) < tolerance


def _asm() -> FrameAssembler:
    return FrameAssembler(AssemblerConfig(objects=OBJECTS, points=POINTS, deadline_s=0.05))


def test_frames_carry_the_mapping_of_the_heartbeats_received_so_far() -> None:
    sched = Schedule(clocks={1: CLOCK}, receivers=dict(RECEIVERS))
    beats = _beats(CLOCK, sched.host_offset_s, 0.0, 12.0)
    frames = _run(_asm(), [*sched.arrivals(12.0), *beats])
    mapped_from = beats[MIN_SAMPLES - 1].host_s
    early = [f for f in frames if f.host_closed_s < mapped_from]
    late = [f for f in frames if f.host_closed_s >= mapped_from]
    assert early
    assert all(f.host_clock is None for f in early)
    assert len(late) > 500
    assert {f.object for f in late} == {"a", "b", "p"}
    drift_from = beats[10].host_s  # the first heartbeat 10 s after the first
    assert sum(f.host_closed_s >= drift_from for f in late) > 50
    for f in late:
        _check_lateness(f, CLOCK, sched.host_offset_s, f.host_closed_s >= drift_from)


def test_feed_messages_gives_the_frames_the_same_mapping() -> None:
    sched = Schedule(clocks={1: CLOCK}, receivers=dict(RECEIVERS))
    events: list[Arrival | _Beat] = [
        *sched.arrivals(6.0),
        *_beats(CLOCK, sched.host_offset_s, 0.0, 6.0),
    ]
    events.sort(key=lambda e: e.host_s)
    one_by_one = _run(_asm(), events)
    asm = _asm()
    batched: list[CycleFrame] = []
    for e in events:
        message: Message = e.heartbeat if isinstance(e, _Beat) else e.sweep
        batched += asm.feed_messages([message], e.host_s)
    batched += asm.poll(math.inf)
    # (the frames come out in another order: nothing is polled between the messages)
    mappings = sorted((f.object, f.index, f.host_clock) for f in one_by_one)
    assert sorted((f.object, f.index, f.host_clock) for f in batched) == mappings
    assert sum(m is not None for *_, m in mappings) > 100


def test_a_restart_voids_the_mapping_at_once_and_the_new_clock_gets_its_own() -> None:
    """Frames after the restart never carry the old clock's mapping, also in the second
    before the new clock's first heartbeat shows the restart."""
    sched = Schedule(clocks={1: CLOCK}, receivers=dict(RECEIVERS))
    restart_s = 6.3  # between two heartbeats
    again = Clock(offset_s=-restart_s * (1 + CLOCK.drift), drift=CLOCK.drift)
    after = Schedule(clocks={1: again}, receivers=dict(RECEIVERS))
    arrivals = sched.arrivals(restart_s)
    arrivals += [a for a in after.arrivals(14.0) if a.strobe_true_s >= restart_s + 0.01]
    beats = _beats(CLOCK, sched.host_offset_s, 0.0, restart_s)
    beats += _beats(again, sched.host_offset_s, restart_s, 14.0)
    asm = _asm()
    frames = _run(asm, [*arrivals, *beats])
    restarted_host = restart_s + sched.host_offset_s
    before = [f for f in frames if f.host_closed_s < restarted_host and f.host_clock]
    new = [f for f in frames if f.host_first_s > restarted_host + 0.1]
    assert len(before) > 100
    assert len(new) > 500
    for f in before:
        _check_lateness(f, CLOCK, sched.host_offset_s, fitted=False)
    first_new_beat = next(b.host_s for b in beats if b.host_s > restarted_host)
    assert any(f.host_closed_s < first_new_beat for f in new)  # the second in question
    for f in new:
        if f.host_clock is not None:
            _check_lateness(f, again, sched.host_offset_s, fitted=False)
    mapped_from = [b.host_s for b in beats if b.host_s > restarted_host][MIN_SAMPLES - 1]
    assert all(f.host_clock is None for f in new if f.host_closed_s < mapped_from)
    assert all(f.host_clock is not None for f in new if f.host_closed_s >= mapped_from)
    assert asm.stats.processor_restarts == 1
    assert asm.stats.host_clock[1].resets == 1  # the heartbeat after found it done


def test_an_unlocked_heartbeat_or_a_new_tick_hz_voids_the_mapping() -> None:
    sched = Schedule(clocks={1: CLOCK}, receivers=dict(RECEIVERS))
    beats = _beats(CLOCK, sched.host_offset_s, 0.0, 6.0)
    asm = _asm()
    _run(asm, [*sched.arrivals(6.0), *beats])
    state = asm.stats.host_clock[1]
    assert state.usable
    assert state.samples == 6
    assert abs(state.offset_s - (sched.host_offset_s - CLOCK.offset_s) - HB_DELAY_S) < 1e-3
    [unlocked] = _beats(CLOCK, sched.host_offset_s, 6.0, 7.0, status=1)
    asm.feed_heartbeat(unlocked.heartbeat, unlocked.host_s)
    assert not asm.stats.host_clock[1].usable
    asm2 = _asm()
    _run(asm2, [*sched.arrivals(6.0), *beats])
    asm2.feed_hello(Hello(1, 0x0100, 50_000_000, 8), beats[-1].host_s + 0.5)
    assert not asm2.stats.host_clock[1].usable


def test_the_mapping_survives_the_pickle_to_a_solver_process() -> None:
    sched = Schedule(clocks={1: CLOCK}, receivers=dict(RECEIVERS))
    frames = _run(_asm(), [*sched.arrivals(6.0), *_beats(CLOCK, sched.host_offset_s, 0.0, 6.0)])
    frame = frames[-1]
    assert frame.host_clock is not None
    assert pickle.loads(pickle.dumps(frame)).host_clock == frame.host_clock
