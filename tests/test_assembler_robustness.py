"""Counters and bounds: duplicates, late, unknown ids, floods, unlocked clocks, batches,
reordering, reference changes, revolution counter wrap."""

from __future__ import annotations

import math
import random
import tomllib
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from simulator.emulator import Emulator
from simulator.scenario import Scenario
from tests.service_harness import SCENARIOS, offline_pipeline
from tests.test_assembler_cycles import (
    OBJECTS,
    POINTS,
    RECEIVERS,
    check_partition,
    keys,
    make,
    run,
    schedule,
    truth_cycle,
)
from tests.test_assembler_schedule import MASK32, Arrival, Schedule
from wmps_acq.assembler import SWEEP_FIELDS, AssemblerConfig, CycleFrame, FrameAssembler
from wmps_acq.assembler.periods import NEW, RevolutionTracker
from wmps_acq.demo.run import demo_config
from wmps_acq.protocol.batch import SWEEP_DTYPE
from wmps_acq.protocol.decode import decode_frame
from wmps_acq.protocol.messages import Heartbeat, Sweep


def content(
    frames: list[CycleFrame], sched: Schedule, after_s: float
) -> set[tuple[str, frozenset]]:  # type: ignore[type-arg]
    """Frames as (object, set of truth sweeps), for frames starting after `after_s` (ref clock)."""
    return {
        (f.object, frozenset(keys(f, sched)))
        for f in frames
        if f.t_start_s > after_s and f.n_sweeps
    }


def test_duplicates_are_dropped_and_counted() -> None:
    sched = schedule()
    arrivals = sched.arrivals(1.0)
    base = make()
    frames = run(base, arrivals)
    doubled = [a for a in arrivals for _ in range(2)]
    asm = make()
    frames2 = run(asm, doubled)
    assert content(frames2, sched, 0.0) == content(frames, sched, 0.0)
    st2, st1 = asm.stats, base.stats
    # A copy arriving after its cycle closed (it was the completing sweep) counts as late.
    extra_warmup = st2.warmup_discards - st1.warmup_discards
    assert st2.duplicates + st2.late + extra_warmup == len(arrivals)
    assert st2.duplicates > 0.5 * len(arrivals)
    assert st2.sweeps_accepted == st1.sweeps_accepted


def test_late_and_unknown_sweeps_are_counted_not_used() -> None:
    sched = schedule()
    arrivals = sched.arrivals(1.0)
    asm = make()
    frames = run(asm, arrivals[: len(arrivals) // 2], flush=False)
    old = arrivals[len(arrivals) // 4]
    host = arrivals[len(arrivals) // 2].host_s
    junk = [
        replace(old.sweep, dt1=old.sweep.dt1 + 1),  # its cycle is long closed: late
        Sweep(9, 1, 1, 0, 5, 1, 2, 3, 3),  # unknown processor
        Sweep(1, 99, 1, 0, 5, 1, 2, 3, 3),  # unknown channel of a known processor
        Sweep(1, 99, 1, 1, 6, 1, 2, 3, 3),
    ]
    for s in junk:
        assert asm.feed_sweep(s, host) == []
    frames += run(asm, arrivals[len(arrivals) // 2 :])
    st = asm.stats
    assert st.late == 1
    assert st.unknown_receivers == {9: 1, 1: 2}
    ref = run(make(), arrivals)
    assert content(frames, sched, 0.0) == content(ref, sched, 0.0)


def test_a_transmitter_that_is_not_configured_changes_nothing_and_is_counted() -> None:
    """A neighbouring cell's transmitter (id 9, 22 rev/s) that the receivers see: its
    sweeps are counted per id and not used. They took part in the cycles, and as the
    slowest it set their pace: 85 cycles in 4 s where the configured transmitters give
    116 (the same cycles as without it, now, and poses that agree with those within their
    stated 1-sigma: the two emulator runs draw their noise apart)."""
    data = tomllib.loads((SCENARIOS / "liu2013.toml").read_text(encoding="utf-8"))
    data |= {"duration_s": 4.0, "obstacles": []}
    own = Scenario.from_dict(data)
    x, y, z = data["transmitters"][0]["translation_mm"]
    foreign = data["transmitters"][0] | {
        "id": 9, "rev_per_s": 22.0, "phase_s": 0.004, "translation_mm": [x + 800.0, y - 900.0, z]
    }
    seen = Scenario.from_dict(data | {"transmitters": [*data["transmitters"], foreign]})
    config = demo_config(own, ("127.0.0.1", 1883), 5005)
    datagrams = list(Emulator(seen).datagrams(seen.duration_s))
    foreign_sweeps = sum(
        isinstance(m := decode_frame(f), Sweep) and m.transmitter_id == 9
        for d in datagrams for f in d.frames
    )
    assert foreign_sweeps > 400
    with_foreign, cycles, _ = offline_pipeline(config, datagrams)
    without, alone, _ = offline_pipeline(config, list(Emulator(own).datagrams(own.duration_s)))
    assert [(c.object, c.index, c.reference_transmitter, c.n_sweeps) for c in cycles] == [
        (c.object, c.index, c.reference_transmitter, c.n_sweeps) for c in alone
    ]
    assert with_foreign.assembler.stats.unknown_transmitters == {9: foreign_sweeps}
    assert 9 not in with_foreign.assembler.stats.tx_sweeps
    poses, reference = with_foreign.solve(cycles).poses, without.solve(alone).poses
    assert len(poses) == len(reference) == len(alone)
    for pose, ref in zip(poses, reference, strict=True):
        assert pose.method == ref.method
        apart = np.abs(np.subtract(pose.position_mm, ref.position_mm))
        assert np.all(apart <= 5.0 * np.hypot(pose.std_position_mm, ref.std_position_mm))


def test_memory_is_bounded_under_a_flood_of_junk() -> None:
    rng = random.Random(7)
    asm = make()
    host = 0.0
    n = 20_000
    for i in range(n):
        host = i * 1e-5
        if i % 2:
            s = Sweep(
                rng.randrange(65536), rng.randrange(256), rng.randrange(256), i, i, 1, 2, 3, 3
            )
        else:  # a known receiver with garbage timing
            u32 = [rng.randrange(2**32) for _ in range(4)]
            s = Sweep(
                1, 1, rng.randrange(256), u32[0], rng.randrange(2**64), u32[1], u32[2], u32[3], 3
            )
        asm.feed_sweep(s, host)
        asm.poll(host)
        assert all(v <= 16 for v in asm.open_cycles().values())
    st = asm.stats
    assert len(st.unknown_receivers) <= 64
    assert sum(st.unknown_receivers.values()) + st.unknown_receivers_pooled == n // 2
    # The real stream afterwards is assembled again (the grid restarts on a run of misfits).
    sched = schedule()
    arrivals = [replace(a, host_s=a.host_s + host) for a in sched.arrivals(3.0)]
    frames = run(asm, arrivals, flush=False)
    good = [f for f in frames if f.object == "a" and f.complete and f.t_start_s > 1.0]
    assert len(good) > 40
    check_partition(good, sched, arrivals)
    # Distinct timestamps of a transmitter it does not wait for, inside one (future, still
    # open) cycle: the cycle stops growing at its cap.
    last = arrivals[-1]
    start = last.sweep.t_sync + round(0.07 * 1e8)
    for i in range(5000):
        asm.feed_sweep(replace(last.sweep, t_sync=start + i, transmitter_id=7), last.host_s)
    assert asm.stats.cycle_overflow >= 5000 - 2 * 64
    held = [f for f in asm.poll(math.inf) if f.object == last_object(last)]
    assert max(f.n_sweeps for f in held) <= 64 * 2


def last_object(a: Arrival) -> str:
    return next(name for name, rx in {**OBJECTS, "p": [POINTS["p"]]}.items() if a.receiver in rx)


def test_unlocked_clock_discards_until_a_heartbeat_clears_it() -> None:
    sched = schedule()
    arrivals = sched.arrivals(2.0)
    asm = make()
    t_lock, t_unlock = 1000.8, 1001.3
    frames: list[CycleFrame] = []
    events = [(t_lock, True), (t_unlock, False)]
    discarded = 0
    for a in arrivals:
        while events and events[0][0] <= a.host_s:
            t, unlocked = events.pop(0)
            frames += asm.feed_heartbeat(Heartbeat(1, 0, int(unlocked), 0), t)
        discarded += t_lock <= a.host_s < t_unlock
        frames += asm.feed_sweep(a.sweep, a.host_s) + asm.poll(a.host_s)
    frames += asm.poll(math.inf)
    assert asm.stats.unlocked_discards == discarded > 0
    a_frames = [f for f in frames if f.object == "a"]
    host_of = {(a.receiver, a.tx, a.n): a.host_s for a in arrivals}
    used = [host_of[k] for f in frames for k in keys(f, sched)]
    assert not [h for h in used if t_lock <= h < t_unlock]
    assert len(used) + discarded + asm.stats.warmup_discards == len(arrivals)
    assert any(f.complete and f.t_start_s > 1.6 for f in a_frames)  # recovered
    assert asm.feed_heartbeat(Heartbeat(77, 0, 1, 0), 1003.0) == []
    assert asm.stats.heartbeats_unknown == 1


def test_batch_form_gives_the_same_frames() -> None:
    sched = schedule()
    arrivals = sched.arrivals(1.0)
    batch = np.array(
        [tuple(getattr(a.sweep, f) for f in SWEEP_FIELDS) for a in arrivals], SWEEP_DTYPE
    )
    hosts = np.array([a.host_s for a in arrivals])
    asm = make()
    frames = asm.feed_sweeps(batch, hosts) + asm.poll(math.inf)
    ref = make()
    frames_ref = [f for a in arrivals for f in ref.feed_sweep(a.sweep, a.host_s)]
    frames_ref += ref.poll(math.inf)
    assert [(f.object, f.index, f.complete) for f in frames] == [
        (f.object, f.index, f.complete) for f in frames_ref
    ]
    for f, g in zip(frames, frames_ref, strict=True):
        assert np.array_equal(f.t_sync_s, g.t_sync_s)
        assert np.array_equal(f.dt2_s, g.dt2_s)


def test_reordering_across_objects_changes_nothing() -> None:
    sched = schedule()
    arrivals = sched.arrivals(2.0)
    delayed = sorted(
        (replace(a, host_s=a.host_s + (0.015 if a.receiver == (1, 3) else 0.0)) for a in arrivals),
        key=lambda a: a.host_s,
    )
    assert content(run(make(), delayed), sched, 0.8) == content(run(make(), arrivals), sched, 0.8)


@settings(max_examples=12, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), jitter=st.floats(0.0, 0.02))
def test_arrival_permutations_within_the_deadline_give_the_same_cycles(
    seed: int, jitter: float
) -> None:
    sched = schedule()
    arrivals = sched.arrivals(1.5)
    rng = random.Random(seed)
    shuffled = sorted(
        (replace(a, host_s=a.host_s + rng.uniform(0, jitter)) for a in arrivals),
        key=lambda a: a.host_s,
    )
    frames = run(make(deadline_s=0.1), shuffled)
    ref = run(make(deadline_s=0.1), arrivals)
    assert content(frames, sched, 0.9) == content(ref, sched, 0.9)
    late = [f for f in frames if f.t_start_s > 0.9]
    assert all(f.complete for f in late[:-3])
    assert len(late) > 20


def test_a_cycle_whose_room_was_made_by_releasing_past_it_is_not_opened_below_the_floor() -> None:
    """A network stall delivers 0.7 s of sweeps at one host time; one sweep of cycle j is
    lost (j waits for its deadline, holding back the complete cycles after it), and the
    sweeps of cycle j + 9 come after those of j + 16. Opening j + 9 with 16 cycles held
    evicts j, which releases j + 1 .. j + 16 but j + 9: j + 9 was then opened below the
    floor, came out after j + 16 and its twin sweep was counted late."""
    sched = Schedule(receivers={(1, 1): (1, 2), (1, 2): (1, 2)})
    arrivals = sched.arrivals(3.0)

    def cycle_of(a: Arrival) -> int:
        return math.floor((a.strobe_true_s - sched.phases[1]) * sched.rates[1] + 1e-9)

    burst = [a for a in arrivals if 1.0 <= a.strobe_true_s < 1.7]
    j = cycle_of(burst[0]) + 1
    lost = next(a for a in burst if cycle_of(a) == j)
    held = [a for a in burst if cycle_of(a) == j + 9]
    others = [a for a in burst if a is not lost and a not in held]
    cut = max(i for i, a in enumerate(others) if cycle_of(a) <= j + 16) + 1
    stalled = [replace(a, host_s=burst[-1].host_s) for a in others[:cut] + held + others[cut:]]
    asm = FrameAssembler(AssemblerConfig(objects={"a": [(1, 1), (1, 2)]}))
    frames = run(asm, [a for a in arrivals if a.strobe_true_s < 1.0] + stalled
                 + [a for a in arrivals if a.strobe_true_s >= 1.7])  # fmt: skip
    indices = [f.index for f in frames]
    assert indices == sorted(set(indices))
    assert asm.stats.cycles_evicted >= 1
    # j + 9's sweeps all came late, so its index is never released: the one gap in
    # the numbering, between the cycles either side of it, and counted as skipped
    index_of = {truth_cycle(sched, 1, k): f.index for f in frames for k in keys(f, sched)}
    assert j + 9 not in index_of
    assert set(range(indices[0], indices[-1] + 1)) - set(indices) == {index_of[j + 8] + 1}
    assert index_of[j + 10] == index_of[j + 8] + 2
    assert asm.stats.cycles_skipped == 1
    assert sum(f.n_sweeps for f in frames) == asm.stats.sweeps_accepted
    assert asm.stats.late == len(held)  # j + 9's sweeps: too late once j + 16 was out


@pytest.mark.parametrize("ahead_s", [0.1, 0.2])
def test_a_lone_sweep_with_a_wild_t_sync_a_few_cycles_ahead_costs_at_most_one_good_sweep(
    ahead_s: float,
) -> None:
    """One CRC-valid SWEEP (a second receiver's, in the same datagram) whose t_sync is
    3-6 cycles ahead, inside max_cycles_ahead. It opened that cycle at once, its deadline
    (from that arrival) closed it, and releasing it skipped the real cycles before it:
    their sweeps, arriving when due, were all late (21 of them at 0.2 s)."""

    def assembled(wild: bool) -> FrameAssembler:
        sched = Schedule(receivers={(1, 1): (1, 2), (1, 2): (1, 2)})
        asm = FrameAssembler(AssemblerConfig(objects={"a": [(1, 1), (1, 2)]}))
        frames: list[CycleFrame] = []
        for a in sched.arrivals(5.0):
            messages = [a.sweep]
            if wild and a.strobe_true_s > 3.0 and a.tx == 2:
                shift = round(ahead_s * 1e8)  # the schedule's processor counts 1e8 ticks/s
                messages.append(replace(a.sweep, channel=2, t_sync=a.sweep.t_sync + shift))
                wild = False
            frames += asm.poll(a.host_s) + asm.feed_messages(messages, a.host_s)
        frames += asm.poll(math.inf)
        indices = [f.index for f in frames]
        assert indices == list(range(indices[0], indices[0] + len(indices)))  # none skipped
        return asm

    clean, hit = assembled(False), assembled(True)
    # the wild sweep is taken into the real cycle it names; one real one may come late
    assert hit.stats.sweeps_accepted >= clean.stats.sweeps_accepted
    assert hit.stats.late <= 1


def with_tx1_visible(
    window: tuple[float, float], duration_s: float
) -> tuple[FrameAssembler, list[Arrival], list[CycleFrame], list[CycleFrame]]:
    """Assemble a stream in which tx 1 (the slower) is seen only in `window` (true s)."""
    sched = schedule()
    arrivals = sched.arrivals(duration_s, visible={1: window})
    asm = make()
    frames = run(asm, arrivals)
    check_partition(frames, sched, arrivals)
    return asm, arrivals, frames, [f for f in frames if f.object == "a"]


def test_reference_transmitter_vanishing_hands_over_to_the_next_slowest() -> None:
    asm, arrivals, frames, a_frames = with_tx1_visible((0.0, 1.2), 2.5)
    assert a_frames[5].reference_transmitter == 1
    after = [f for f in a_frames if f.t_start_s > 0.5 + 1.4]
    assert after
    assert {f.reference_transmitter for f in after} == {2}
    assert all(f.complete for f in after[3:-1])
    for f in after:  # one revolution of tx 2 per receiver and cycle
        assert sorted(f.receiver.tolist()) == [0, 1]
    assert asm.stats.reference_switches >= 1
    used = sum(f.n_sweeps for f in frames)
    st = asm.stats
    assert used + st.warmup_discards + st.late == len(arrivals)
    assert [f.index for f in a_frames] == list(range(len(a_frames)))


@pytest.mark.parametrize("back_s", [1.2, 2.0, 3.0, 4.0])
def test_an_occluded_object_keeps_its_reference_and_every_sweep(back_s: float) -> None:
    """The object sees nothing in [1.0, back_s) s (someone walks by), then both
    transmitters again. Where the faster one's strobe came back first, the reference was
    taken for lost (gone 3 periods in data time, as everything was): the grid switched to
    the faster transmitter and back, and a revolution was dropped as late."""
    sched = Schedule(receivers={(1, 1): (1, 2), (1, 2): (1, 2)})
    arrivals = [a for a in sched.arrivals(back_s + 1.0) if not 1.0 <= a.strobe_true_s < back_s]
    asm = FrameAssembler(AssemblerConfig(objects={"a": [(1, 1), (1, 2)]}))
    frames = run(asm, arrivals)
    check_partition(frames, sched, arrivals)
    st = asm.stats
    assert (st.reference_switches, st.late) == (0, 0)
    assert sum(f.n_sweeps for f in frames) + st.warmup_discards == len(arrivals)
    assert {f.reference_transmitter for f in frames} == {1}


def test_a_slower_transmitter_appearing_becomes_the_reference() -> None:
    _, _, _, a_frames = with_tx1_visible((0.9, 9.0), 2.0)
    assert a_frames[0].reference_transmitter == 2
    late = [f for f in a_frames if f.t_start_s > 0.5 + 1.2]
    assert {f.reference_transmitter for f in late} == {1}
    assert all(f.complete for f in late[3:-1])


@pytest.mark.parametrize(
    ("rates", "appears_s"),
    # 0.85..1.1 s: every phase of the switch against the grid, 0.9, 0.93, 0.97 and 1.01 too
    [
        pytest.param(None, round(0.85 + 0.01 * i, 2), id=f"30-35-{0.85 + 0.01 * i:.2f}")
        for i in range(26)
    ]
    + [  # a reference 2.5x faster: the old grid's last cycle has always closed before the switch
        pytest.param(
            {1: 20.0, 2: 50.0}, round(0.85 + 0.023 * i, 3), id=f"20-50-{0.85 + 0.023 * i:.3f}"
        )
        for i in range(8)
    ],
)
def test_a_slower_transmitter_appearing_costs_only_its_own_first_revolutions(
    rates: dict[int, float] | None, appears_s: float
) -> None:
    """At the switch to the slower transmitter the old grid's last cycle is cut or stretched
    to the new grid's first boundary. Stretched, it holds two (or more) revolutions of its
    own reference, the faster transmitter: its expectation counted one, and (by the float
    error of predicting the new reference's strobe at its end) counted that strobe or not,
    so it closed complete short of the faster transmitter's last revolution in it, whose
    sweeps came late (appears_s = 0.9, 1.01; 0.93, 0.97 only by the errors cancelling).
    Where that cycle had closed before the switch (0.85, 1.05), stretching it made the
    faster transmitter's next revolution late: the old grid's next cycle, cut at the
    boundary, takes it."""
    sched = schedule() if rates is None else Schedule(receivers=dict(RECEIVERS), rates=rates)
    arrivals = sched.arrivals(2.0, visible={1: (appears_s, 9.0)})
    asm = make()
    frames = run(asm, arrivals)
    check_partition(frames, sched, arrivals)
    used = {tuple(k) for f in frames for k in keys(f, sched)}
    unused = [a for a in arrivals if a.strobe_true_s > 0.6 and (a.receiver, a.tx, a.n) not in used]
    # the newcomer's sweeps until it is expected: its first two revolutions, nothing else
    assert {a.tx for a in unused} == {1}
    assert len({a.n for a in unused}) == 2
    assert asm.stats.cycles_skipped == 0


def test_revolution_counter_wrap_keeps_the_strobe_period() -> None:
    trk = RevolutionTracker()
    assert trk.observe(MASK32, 1_000, 0) == NEW
    assert trk.observe(0, 3_334_333, 0) == NEW
    assert trk.period_ticks == 3_333_333
    sched = Schedule(receivers=dict(RECEIVERS), rev_start={1: MASK32 - 10})
    arrivals = sched.arrivals(1.5, zero_period=True)
    asm = make()
    frames = run(asm, arrivals)
    check_partition(frames, sched, arrivals)
    assert abs(asm.stats.tx_period_s[1] - 1 / 30) < 1e-7
    late = [f for f in frames if f.object == "a" and f.t_start_s > 1.0]
    assert all(f.complete for f in late[:-1])
    # the measured period schedules the cycles; each sweep's own period, unknown (0),
    # stays unknown in its row, so its angle comes from the configured speed
    assert late
    for f in late:
        assert np.all(f.period_s == 0.0)


def _out_of_wire_range(s: Sweep) -> list[dict[str, float]]:
    """Changes of ``s`` that give one field the wire cannot carry, each a distinct sweep."""
    return [
        # channel + 256 of the processor before: the same route key as (processor, channel)
        {"processor_id": s.processor_id - 1, "channel": s.channel + 256, "dt1": s.dt1 + 999},
        {"transmitter_id": s.transmitter_id + 256, "dt1": s.dt1 + 999},
        {"t_sync": -s.t_sync},
        {"t_sync": s.t_sync + 2.0**64},
        {"revolution": s.revolution + (1 << 32)},
        {"dt1": -s.dt1},
        {"period": float("nan")},
        {"flags": 256 + s.flags},
    ]


def test_a_sweep_the_wire_cannot_carry_cannot_be_built() -> None:
    """`Sweep`'s fields have the wire's widths: each change that leaves them raises where
    the caller builds it, before any assembler sees it (NaN, not an integer: TypeError)."""
    good = schedule().arrivals(0.1)[0].sweep
    for change in _out_of_wire_range(good):
        with pytest.raises((OverflowError, TypeError)):
            replace(good, **change)  # type: ignore[arg-type]


def test_rows_the_wire_cannot_carry_are_counted_and_change_nothing() -> None:
    """A library caller's rows with a field out of the wire's range (a float array holds
    any of them), each fed in one `feed_sweeps` before the good sweep it copies, are
    dropped and counted, and every cycle is the same as without them: none of them is
    taken for another receiver's or transmitter's sweep, none raises and loses the good
    row after it."""
    sched = schedule()
    arrivals = sched.arrivals(1.0)
    reference = make()
    ref = run(reference, arrivals)
    asm = make()
    dtype = np.dtype([(f, "<f8") for f in SWEEP_FIELDS])
    frames: list[CycleFrame] = []
    n_bad = 0
    for k, a in enumerate(arrivals):
        frames += asm.poll(a.host_s)
        row = {f: float(getattr(a.sweep, f)) for f in SWEEP_FIELDS}
        bad = [{**row, **change} for change in _out_of_wire_range(a.sweep)] if k % 5 == 0 else []
        n_bad += len(bad)
        rows = [tuple(r[f] for f in SWEEP_FIELDS) for r in [*bad, row]]
        frames += asm.feed_sweeps(np.array(rows, dtype), a.host_s)
    frames += asm.poll(math.inf)
    st, st_ref = asm.stats, reference.stats
    assert n_bad > 0
    assert st.invalid_sweeps == n_bad
    assert st.sweeps_in == st_ref.sweeps_in + n_bad
    assert (st.sweeps_accepted, st.duplicates, st.unknown_receivers) == (
        st_ref.sweeps_accepted, st_ref.duplicates, st_ref.unknown_receivers
    )
    assert [(f.object, f.index, f.complete) for f in frames] == [
        (f.object, f.index, f.complete) for f in ref
    ]
    for f, g in zip(frames, ref, strict=True):
        for name in ("receiver", "transmitter", "t_sync_s", "dt1_s", "dt2_s", "period_s"):
            assert np.array_equal(getattr(f, name), getattr(g, name)), name


def test_batch_rows_the_wire_cannot_carry_are_counted() -> None:
    """A signed integer dtype lets a caller pass a negative t_sync or channel too: those
    rows are dropped and counted, and none is taken for an unknown receiver."""
    sched = schedule()
    arrivals = sched.arrivals(0.3)
    dtype = np.dtype([(f, "<i8") for f in SWEEP_FIELDS])
    good = [tuple(getattr(a.sweep, f) for f in SWEEP_FIELDS) for a in arrivals]
    rows = [*good, (1, -1, 1, 0, 5, 1, 2, 3, 3, 0), (1, 1, 1, 0, -5, 1, 2, 3, 3, 0)]
    asm = make()
    asm.feed_sweeps(np.array(rows, dtype), arrivals[-1].host_s)
    assert asm.stats.invalid_sweeps == 2
    assert asm.stats.unknown_receivers == {}
