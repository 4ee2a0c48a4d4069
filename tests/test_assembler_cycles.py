"""Cycle assembly on one processor: partition, completeness, deadline, counters, bounds.

Truth: the schedule's analytic strobe times. A sweep belongs to truth cycle m
when its strobe lies in [S_m, S_m+1) of the slowest transmitter (tx 1, 30 rev/s).
"""

from __future__ import annotations

import math
from collections.abc import Iterable

import numpy as np
import pytest

from tests.test_assembler_schedule import Arrival, Schedule
from wmps_acq.assembler import AssemblerConfig, CycleFrame, FrameAssembler

DEADLINE = 0.05
OBJECTS = {"a": [(1, 1), (1, 2)], "b": [(1, 3)]}
POINTS = {"p": (1, 4)}
RECEIVERS = {(1, 1): (1, 2), (1, 2): (1, 2), (1, 3): (1, 2), (1, 4): (2,)}

Key = tuple[tuple[int, int], int, int]


def make(**kw: object) -> FrameAssembler:
    kw.setdefault("deadline_s", DEADLINE)
    cfg = AssemblerConfig(objects=OBJECTS, points=POINTS, **kw)  # type: ignore[arg-type]
    return FrameAssembler(cfg)


def schedule() -> Schedule:
    return Schedule(receivers=dict(RECEIVERS))


def run(
    asm: FrameAssembler, arrivals: Iterable[Arrival], *, flush: bool = True
) -> list[CycleFrame]:
    """Feed in order, polling at each arrival as the service's timer would, then flush."""
    out: list[CycleFrame] = []
    for a in arrivals:
        out += asm.poll(a.host_s)
        out += asm.feed_sweep(a.sweep, a.host_s)
    if flush:
        out += asm.poll(math.inf)
    return out


def keys(frame: CycleFrame, sched: Schedule) -> list[Key]:
    """Identify each row with its truth revolution through the reference clock."""
    clock = sched.clocks[frame.reference_processor]
    out = []
    for r, tx, t in zip(frame.receiver, frame.transmitter, frame.t_sync_s, strict=True):
        true = clock.true_time(float(t))
        n = round((true - sched.phases[int(tx)]) * sched.rates[int(tx)])
        assert abs(sched.strobe(int(tx), n) - true) < 1e-6
        out.append((frame.receivers[int(r)], int(tx), n))
    return out


def truth_cycle(sched: Schedule, ref: int, key: Key) -> int:
    _, tx, n = key
    return math.floor((sched.strobe(tx, n) - sched.phases[ref]) * sched.rates[ref] + 1e-9)


def check_partition(
    frames: list[CycleFrame], sched: Schedule, arrivals: list[Arrival], ref: int = 1
) -> dict[str, list[CycleFrame]]:
    """Each sweep in at most one frame; each frame exactly one truth cycle; indices follow it."""
    seen: set[Key] = set()
    by_obj: dict[str, list[CycleFrame]] = {}
    for f in frames:
        ks = keys(f, sched)
        assert len(set(ks)) == len(ks), "a sweep twice in one frame"
        assert not seen & set(ks), "a sweep in two frames"
        seen |= set(ks)
        if f.reference_transmitter == ref:
            assert len({truth_cycle(sched, ref, k) for k in ks}) <= 1
        by_obj.setdefault(f.object, []).append(f)
    for obj_frames in by_obj.values():
        idx = [f.index for f in obj_frames]
        assert idx == sorted(idx)
        assert len(set(idx)) == len(idx)
    return by_obj


def test_each_sweep_in_exactly_one_cycle_of_its_truth_interval() -> None:
    sched = schedule()
    arrivals = sched.arrivals(2.0)
    asm = make()
    frames = run(asm, arrivals)
    by_obj = check_partition(frames, sched, arrivals)
    st = asm.stats
    used = sum(f.n_sweeps for f in frames)
    assert used + st.warmup_discards == len(arrivals) == st.sweeps_in
    assert used == st.sweeps_accepted
    assert st.duplicates == st.late == st.unsynced_discards == 0
    clock = sched.clocks[1]
    for name in ("a", "b"):
        fs = by_obj[name]
        assert [f.index for f in fs] == list(range(len(fs)))  # no gaps
        assert all(f.reference_transmitter == 1 for f in fs)
        m0 = truth_cycle(sched, 1, keys(fs[0], sched)[0])
        for f in fs:
            m = {truth_cycle(sched, 1, k) for k in keys(f, sched)}
            assert m == {m0 + f.index}
            assert abs(f.t_start_s - clock.ticks(sched.strobe(1, m0 + f.index)) / 1e8) < 1e-6
            assert abs(f.t_end_s - f.t_start_s - 1 / 30) < 1e-6
        # Every truth sweep after warm-up is in its cycle: full cycles hold 1 strobe of tx 1
        # and 1 or 2 of tx 2 per receiver. Cycles opened before any closed had no expectation
        # (deadline); from then on all but the last (flushed) close complete.
        n_rx = len(OBJECTS[name])
        assert all(f.n_expected == 0 for f in fs[:3] if not f.complete)
        for f in fs[3:-1]:
            assert f.complete
            assert not f.missing
            n_tx2 = int(np.count_nonzero(f.transmitter == 2))
            assert int(np.count_nonzero(f.transmitter == 1)) == n_rx
            assert n_tx2 in (n_rx, 2 * n_rx)
            assert f.n_sweeps == f.n_expected
    # The point sees only tx 2 (35 rev/s): it is its own reference.
    assert {f.reference_transmitter for f in by_obj["p"]} == {2}
    assert by_obj["p"][1].n_sweeps == 1


def test_dt_and_period_keep_the_processor_tick_ratio() -> None:
    sched = schedule()
    arrivals = sched.arrivals(0.6)
    frames = run(make(), arrivals)
    by_key = {(a.receiver, a.tx, a.n): a.sweep for a in arrivals}
    rows = 0
    for f in frames:
        for i, k in enumerate(keys(f, sched)):
            s = by_key[k]
            assert f.dt1_s[i] == pytest.approx(s.dt1 / 1e8, rel=1e-12)
            assert f.dt2_s[i] / f.period_s[i] == pytest.approx(s.dt2 / s.period, rel=1e-12)
            assert f.valid1[i]
            assert f.valid2[i]
            assert not f.weak[i]
            assert f.quality[i] == 200
            rows += 1
    assert rows > 50


def test_complete_cycle_is_returned_by_the_feed_that_completes_it() -> None:
    sched = schedule()
    arrivals = sched.arrivals(1.0)
    asm = make()
    completed = 0
    for a in arrivals:
        polled = asm.poll(a.host_s)
        assert not [f for f in polled if f.index >= 3], "a deadline close in a lossless stream"
        for f in asm.feed_sweep(a.sweep, a.host_s):
            if f.index >= 3:
                assert f.complete
                assert f.host_closed_s == a.host_s
                assert (a.receiver, a.tx, a.n) in keys(f, sched)
                completed += 1
    assert completed > 3 * 20


def test_lost_sweep_closes_at_the_deadline_and_not_before() -> None:
    sched = schedule()
    arrivals = sched.arrivals(1.0)
    lost = next(a for a in arrivals if a.receiver == (1, 2) and a.tx == 2 and a.strobe_true_s > 0.6)
    stream = [a for a in arrivals if a is not lost]
    frames = run(make(), stream)
    target = [f for f in frames if f.object == "a" and not f.complete and f.index >= 3]
    assert len(target) == 2  # the lost sweep's cycle, and the last one (flushed)
    f = target[0]
    assert f.missing == ((1, 2),)  # receiver index 1, transmitter 2
    assert f.n_sweeps == f.n_expected - 1
    assert truth_cycle(sched, 1, ((1, 2), 2, lost.n)) in {
        truth_cycle(sched, 1, k) for k in keys(f, sched)
    }
    # Again with an exact poll clock around first arrival + deadline.
    asm = make()
    closing = f.host_first_s + DEADLINE
    for a in stream:
        if a.host_s >= closing:
            break
        released = asm.feed_sweep(a.sweep, a.host_s) + asm.poll(a.host_s)
        assert not [g for g in released if g.object == "a" and g.index >= f.index]
    assert not [g for g in asm.poll(closing - 1e-6) if g.object == "a" and g.index >= f.index]
    released = [g for g in asm.poll(closing) if g.object == "a"]
    assert released[0].index == f.index
    assert not released[0].complete
    # Cycles that completed meanwhile were held for index order and follow it at once.
    assert all(g.complete for g in released[1:])
    assert [g.index for g in released] == list(range(f.index, f.index + len(released)))


_TYPED_ROWS = [  # as `Row` says: the packed fast path
    (1, 2, 0.55, 2**40 + 1, 7, 1e-8, 0.02, 3, 200, 3e-6),
    (0, 2, 0.51, np.int64(5), True, 1 / 3, 0.0, np.uint8(1), 0, 3e-6),
    (0, 1, 0.52, 2_000_001, 2_000_000, 1e-8, 0.02, 2, 9, 0.0),
    (0, 1, 0.52, 1, 2, 1e-8, 0.02, 3, 9, 0.0),  # same strobe: after its twin (stable sort)
]
_ODD_ROWS = [  # a float and an out-of-range int where `Row` has ints: read as doubles
    (1, 2, 0.55, 2**70, 7.5, 1e-8, 0.02, 3, 200, 1e-6),
    (0, 1, 0.52, 2_000_001, 2_000_000, 1e-8, 0.02, 2.0, 9, 2),
]


@pytest.mark.parametrize("rows", [_TYPED_ROWS, _ODD_ROWS])
def test_cycle_rows_convert_as_numpy_would(rows: list[tuple[object, ...]]) -> None:
    """`OpenCycle.to_frame` converts its rows in one compiled loop; the frame must be what
    converting them with ``np.array(rows, dtype=float64)`` gives, for any number type a row
    may hold."""
    from wmps_acq.assembler.open_cycle import OpenCycle

    cyc = OpenCycle(3, 1, 0.5, 0.6, 10.0)
    cyc.set_rows(rows)
    frame, seen, n_invalid = cyc.to_frame("a", "object", ((1, 1), (1, 2)), 1)
    a = np.array(rows, dtype=np.float64)
    a = a[np.lexsort((a[:, 2], a[:, 1], a[:, 0]))]
    flags = a[:, 7].astype(np.int64)
    dt1, dt2, period = a[:, 3] * a[:, 5], a[:, 4] * a[:, 5], a[:, 6]
    invalid1 = ((flags & 1) != 0) & (period > 0) & (dt1 >= period)
    invalid2 = ((flags & 2) != 0) & (period > 0) & (dt2 >= period)
    expected = {
        "receiver": a[:, 0].astype(np.int64),
        "transmitter": a[:, 1].astype(np.int64),
        "t_sync_s": a[:, 2].copy(),
        "dt1_s": dt1,
        "dt2_s": dt2,
        "period_s": period.copy(),
        "valid1": ((flags & 1) != 0) & ~invalid1,
        "valid2": ((flags & 2) != 0) & ~invalid2,
        "weak": (flags & 4) != 0,
        "quality": a[:, 8].astype(np.uint8),
        "period_change_rms": a[:, 9].copy(),
    }
    for name, want in expected.items():
        got = getattr(frame, name)
        assert got.dtype == want.dtype, name
        assert got.tobytes() == want.tobytes(), name
    assert n_invalid == int(np.count_nonzero(invalid1) + np.count_nonzero(invalid2))
    assert seen == frozenset((expected["receiver"] * 256 + expected["transmitter"]).tolist())
