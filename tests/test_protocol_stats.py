"""Sequence accounting (loss, reordering, duplicates, restarts) and frame attribution."""

from __future__ import annotations

import random
import sys
from typing import Any

import hypothesis.strategies as st
from hypothesis import given, settings

from wmps_acq.protocol import (
    BatchDecoder,
    FrameAccounting,
    Hello,
    InputStats,
    SeqEvent,
    SequenceTracker,
    StreamFramer,
    Sweep,
    encode_frame,
    encode_message,
)
from wmps_acq.protocol.datagram import decode_datagrams


def observe_all(tracker: SequenceTracker, seqs: list[int]) -> list[SeqEvent]:
    return [tracker.observe(s) for s in seqs]


def test_in_order_gap_late_duplicate() -> None:
    t = SequenceTracker()
    events = observe_all(t, [10, 11, 14, 12, 12, 13, 14])
    assert events == [
        SeqEvent.FIRST,
        SeqEvent.IN_ORDER,
        SeqEvent.GAP,
        SeqEvent.LATE,
        SeqEvent.DUPLICATE,
        SeqEvent.LATE,
        SeqEvent.DUPLICATE,
    ]
    assert (t.lost, t.late, t.duplicates) == (0, 2, 2)
    assert t.last_seq == 14


def test_wrap_from_65535_to_0_is_in_order() -> None:
    t = SequenceTracker()
    assert observe_all(t, [65534, 65535, 0, 1]) == [
        SeqEvent.FIRST,
        SeqEvent.IN_ORDER,
        SeqEvent.IN_ORDER,
        SeqEvent.IN_ORDER,
    ]
    t.observe(3)
    assert t.lost == 1
    assert t.observe(2) is SeqEvent.LATE
    assert t.lost == 0


def test_frames_older_than_the_window_are_stale() -> None:
    t = SequenceTracker(window=8)
    observe_all(t, [0, 20])  # 19 lost, only the 8 newest remembered
    assert t.lost == 19
    assert t.observe(5) is SeqEvent.STALE
    assert t.observe(15) is SeqEvent.LATE
    assert (t.lost, t.stale) == (18, 1)


def test_hello_after_restart_resets_and_periodic_hello_does_not() -> None:
    t = SequenceTracker()
    observe_all(t, list(range(100, 110)))
    assert t.observe(110, is_hello=True) is SeqEvent.IN_ORDER  # the every-10-s HELLO
    assert t.observe(112, is_hello=True) is SeqEvent.GAP
    assert t.lost == 1
    assert t.observe(0, is_hello=True) is SeqEvent.RESTART  # rebooted processor
    assert observe_all(t, [1, 2]) == [SeqEvent.IN_ORDER, SeqEvent.IN_ORDER]
    assert (t.restarts, t.lost, t.duplicates) == (1, 1, 0)
    assert t.observe(2, is_hello=True) is SeqEvent.DUPLICATE  # a duplicated HELLO


#: Restarts whose HELLO (seq 0) could pass for something else. Near the wrap it is
#: within the reordering window ahead of the old newest frame, and in the second case
#: seq 0 of the old start-up is missing too, so it could pass for that late frame; in
#: the third the old sequence began at 0 and is still within the window of it, so the
#: HELLO repeats the old start-up's seq: taken for a duplicate, the frame after it
#: makes it the restart it was. WSP/1: a HELLO resets the processor's tracking; seq 0
#: is a start-up's first frame. Values: (old seqs, lost before, the HELLO's event).
NEAR_WRAP_RESTARTS = {
    "gap-ahead": (list(range(65000, 65500)), 0, SeqEvent.RESTART),
    # 65535 and 0 lost
    "fills-an-old-gap": ([*range(65530, 65535), *range(1, 300)], 2, SeqEvent.RESTART),
    "within-the-window-of-the-old-start": (list(range(500)), 0, SeqEvent.DUPLICATE),
}


def _near_wrap_run(old: list[int]) -> list[tuple[int, bool]]:
    """(seq, is HELLO) of ``old`` SWEEPs, then the restarted processor's HELLO and 9 SWEEPs."""
    return [(s, False) for s in old] + [(0, True)] + [(s, False) for s in range(1, 10)]


def test_a_start_up_hello_resets_even_near_the_wrap() -> None:
    for name, (old, lost_before, hello_event) in NEAR_WRAP_RESTARTS.items():
        t = SequenceTracker()
        events = [t.observe(seq, hello) for seq, hello in _near_wrap_run(old)]
        assert events[len(old)] is hello_event, name
        assert set(events[len(old) + 1 :]) == {SeqEvent.IN_ORDER}, name
        assert (t.restarts, t.lost, t.late, t.duplicates, t.last_seq) == (
            1, lost_before, 0, 0, 9
        ), name  # fmt: skip


def test_a_start_up_hello_resets_on_every_decoding_path() -> None:
    """The stream framer, the batch decoder and the UDP datagram decoder agree."""
    for name, (old, lost_before, _) in NEAR_WRAP_RESTARTS.items():
        hello, sweep = Hello(5, 1, 100, 2), Sweep(5, 1, 1, 0, 0, 1, 2, 3, 3, 0)
        frames = [encode_message(hello if h else sweep, seq) for seq, h in _near_wrap_run(old)]
        stream, framer = FrameAccounting(), StreamFramer()
        for f in framer.feed(b"".join(frames)):
            stream.decode(f, "in", framer.stats)
        batch = BatchDecoder("in")
        batch.feed(b"".join(frames))
        udp = FrameAccounting()
        decode_datagrams(frames, "udp:a", udp, InputStats())  # one frame per datagram
        for accounting in (stream, batch.accounting, udp):
            p5 = accounting.as_dict()["5"]
            assert (p5["restarts"], p5["lost"], p5["late"], p5["duplicates"]) == (
                1, lost_before, 0, 0
            ), name  # fmt: skip


def test_a_repeated_start_up_hello_is_a_duplicate_not_a_restart() -> None:
    t = SequenceTracker()
    assert t.observe(0, is_hello=True) is SeqEvent.FIRST
    assert [t.observe(s) for s in range(1, 6)] == [SeqEvent.IN_ORDER] * 5
    assert t.observe(0, is_hello=True) is SeqEvent.DUPLICATE  # the network repeated it
    assert t.observe(6) is SeqEvent.IN_ORDER
    assert (t.restarts, t.lost, t.duplicates) == (0, 0, 1)


def test_a_restart_before_the_sequence_passed_the_old_start_is_a_restart() -> None:
    """A processor restarted 5,000 frames after its start-up: its HELLO seq 0 unwraps to
    the old start-up's, but is far older than the reordering window: not a duplicate."""
    t = SequenceTracker()
    assert t.observe(0, is_hello=True) is SeqEvent.FIRST
    observe_all(t, list(range(1, 5001)))
    assert t.observe(0, is_hello=True) is SeqEvent.RESTART
    observe_all(t, list(range(100, 200)))  # 1..99 of the new start-up lost
    assert (t.restarts, t.lost, t.duplicates, t.stale, t.last_seq) == (1, 99, 0, 0, 199)


def test_a_repeated_start_up_hello_followed_by_a_late_frame_is_still_a_duplicate() -> None:
    t = SequenceTracker()
    assert t.observe(0, is_hello=True) is SeqEvent.FIRST
    observe_all(t, [1, 2, 3, 5, 6])  # 4 missing
    assert t.observe(0, is_hello=True) is SeqEvent.DUPLICATE
    assert t.observe(4) is SeqEvent.LATE  # the old sequence's own frame: no restart
    assert (t.restarts, t.lost, t.late, t.duplicates) == (0, 0, 1, 1)


@settings(max_examples=200, deadline=None)
@given(
    n=st.integers(1, 3000),
    start=st.integers(0, 0xFFFF),
    seed=st.integers(0, 2**32 - 1),
)
def test_lost_equals_dropped_under_reordering_and_duplication(
    n: int, start: int, seed: int
) -> None:
    rng = random.Random(seed)
    kept = [0] + [i for i in range(1, n) if rng.random() > 0.1]
    dropped = n - len(kept)
    arrivals = list(kept)
    for i in range(1, len(arrivals) - 1):  # local reordering, never before the first
        if rng.random() < 0.2:
            j = min(len(arrivals) - 1, i + rng.randint(1, 5))
            arrivals[i], arrivals[j] = arrivals[j], arrivals[i]
    duplicates = 0
    out: list[int] = []
    for a in arrivals:
        out.append(a)
        if rng.random() < 0.05:
            out.append(a)
            duplicates += 1
    t = SequenceTracker()
    observe_all(t, [(start + a) % 65536 for a in out])
    # frames dropped at the very end are not visible as gaps yet
    trailing = n - 1 - max(kept)
    assert t.lost == dropped - trailing
    assert t.duplicates == duplicates


def test_accounting_attributes_frames_to_processors() -> None:
    acc = FrameAccounting()
    stats = InputStats()
    frames = [
        encode_message(Hello(7, 1, 100, 2), 0),
        encode_message(Sweep(7, 1, 1, 0, 0, 1, 2, 3, 3, 0), 1),
        encode_frame(0x42, b"", 2),  # unknown type: attributed to the only processor seen
        encode_frame(0x10, b"\x07\x00short", 3),  # short SWEEP, processor id readable
        encode_message(Sweep(7, 1, 1, 0, 0, 1, 2, 3, 3, 0), 4),
    ]
    decoded = [acc.decode(f, "udp:a", stats) for f in frames]
    assert [type(d).__name__ for d in decoded] == [
        "Hello",
        "Sweep",
        "NoneType",
        "NoneType",
        "Sweep",
    ]
    p7 = acc.as_dict()["7"]
    assert p7["frames"] == {"hello": 1, "sweep": 3, "0x42": 1}
    assert (p7["unknown_types"], p7["short_payloads"], p7["lost"]) == (1, 1, 0)
    assert (stats.unknown_types, stats.short_payloads) == (0, 0)


def test_unattributable_frames_are_counted_on_the_input() -> None:
    acc = FrameAccounting()
    stats = InputStats()
    acc.decode(encode_frame(0x42, b"", 0), "serial:x", stats)  # nobody seen yet
    acc.decode(encode_message(Hello(1, 1, 1, 1), 0), "serial:x", stats)
    acc.decode(encode_message(Hello(2, 1, 1, 1), 0), "serial:x", stats)
    acc.decode(encode_frame(0x42, b"", 1), "serial:x", stats)  # two processors: ambiguous
    acc.decode(encode_frame(0x01, b"\x01", 1), "serial:x", stats)  # too short for an id
    assert (stats.unknown_types, stats.short_payloads) == (2, 1)


def test_forged_processor_ids_cannot_grow_memory_without_bound() -> None:
    acc = FrameAccounting(max_processors=4)
    stats = InputStats()
    for pid in range(10):
        message = acc.decode(encode_message(Hello(pid, 1, 1, 1), 0), "udp:x", stats)
        assert message == Hello(pid, 1, 1, 1)  # still decoded ...
    assert sorted(acc.processors) == [0, 1, 2, 3]  # ... but only the first four tracked
    assert acc.untracked_frames == 6
    acc.decode(encode_frame(0x10, b"\x09\x00", 1), "udp:x", stats)  # short, untracked id
    assert acc.untracked_frames == 7


def test_batch_path_tracks_the_same_processors_at_the_cap() -> None:
    frames = b"".join(
        encode_message(Sweep(pid, 0, 0, 0, 0, 1, 2, 3, 3, 0), seq)
        for seq, pid in enumerate([9, 3, 7, 3, 1, 8, 9])
    )
    scalar, framer = FrameAccounting(max_processors=3), StreamFramer()
    for f in framer.feed(frames):
        scalar.decode(f, "in", framer.stats)
    decoder = BatchDecoder("in", accounting=FrameAccounting(max_processors=3))
    decoder.feed(frames)
    assert sorted(scalar.processors) == sorted(decoder.accounting.processors) == [3, 7, 9]
    assert scalar.untracked_frames == decoder.accounting.untracked_frames == 2


def test_a_delayed_duplicate_of_a_periodic_hello_is_a_duplicate_not_a_restart() -> None:
    """The network repeats the every-10-s HELLO after frames that followed it: a copy of
    a frame already received, within the window. Taken for a restart, it moved the
    newest frame back, so the frames received after the HELLO were counted lost and
    their copies not as duplicates."""
    t = SequenceTracker()
    observe_all(t, list(range(3890, 3898)))
    assert t.observe(3898, is_hello=True) is SeqEvent.IN_ORDER
    assert t.observe(3899) is SeqEvent.IN_ORDER  # the HELLO's datagram: HELLO, HEARTBEAT
    assert t.observe(3898, is_hello=True) is SeqEvent.DUPLICATE  # the HELLO's copy alone
    assert t.observe(3900) is SeqEvent.IN_ORDER
    assert t.observe(3898, is_hello=True) is SeqEvent.DUPLICATE  # the datagram's copy
    assert t.observe(3899) is SeqEvent.DUPLICATE
    assert (t.restarts, t.lost, t.duplicates, t.last_seq) == (0, 0, 3, 3900)


def test_a_hello_beyond_the_window_either_way_is_still_a_restart() -> None:
    """A processor restarted without its start-up HELLO (lost): its next periodic HELLO
    resets the tracking when it is no frame of the window."""
    for hello_seq in (3000, 9000):  # behind and ahead of the window of 5000..6000
        t = SequenceTracker()
        observe_all(t, list(range(5000, 6000)))
        assert t.observe(hello_seq, is_hello=True) is SeqEvent.RESTART, hello_seq
        assert t.observe(hello_seq + 1) is SeqEvent.IN_ORDER, hello_seq
        assert (t.restarts, t.lost, t.duplicates) == (1, 0, 0), hello_seq


class _ReferenceTracker:
    """The sequence accounting's rules with the missing frames as a plain set of unwrapped
    seqs, filled and trimmed to the window frame by frame (`SequenceTracker` keeps them as
    bits; the counting must be the same whatever the seqs)."""

    def __init__(self, window: int) -> None:
        self.window = window
        self.lost = self.late = self.duplicates = self.stale = self.restarts = 0
        self.last: int | None = None
        self.start = 0
        self.repeated_start = False
        self.missing: set[int] = set()

    def counters(self) -> tuple[int, int, int, int, int, int | None]:
        last = None if self.last is None else self.last % 65536
        return (self.lost, self.late, self.duplicates, self.stale, self.restarts, last)

    def _trim(self) -> None:
        assert self.last is not None
        self.missing = {s for s in self.missing if s >= self.last - self.window}

    def _restart(self, last: int) -> None:
        self.last = self.start = last
        self.missing = set()
        self.restarts += 1

    def observe(self, seq: int, is_hello: bool = False) -> SeqEvent:
        if self.last is None:
            self.last = self.start = seq
            return SeqEvent.FIRST
        last = self.last
        if seq == (last + 1) % 65536 and not self.missing and self.window > 0:  # in order
            self.last = last + 1  # (a HELLO seq 0 just after 65535 too: no restart)
            self.repeated_start = False
            return SeqEvent.IN_ORDER
        if self.repeated_start:
            self.repeated_start = False
            step = (seq - last) % 65536
            behind = last + step - (65536 if step else 0)
            if not 0 < step < 32768 and 0 < seq <= self.window and behind not in self.missing:
                self.duplicates -= 1
                self._restart(0)
                last = 0
        delta = (seq - last) % 65536
        delta -= 65536 if delta >= 32768 else 0
        if delta == 0:
            self.duplicates += 1
            return SeqEvent.DUPLICATE
        absolute = last + delta
        start_up = is_hello and seq == 0
        if start_up and absolute == self.start and last - self.start <= self.window:
            self.duplicates += 1
            self.repeated_start = True
            return SeqEvent.DUPLICATE
        if delta < 0 and absolute in self.missing and not start_up:
            self.missing.remove(absolute)
            self.lost -= 1
            self.late += 1
            return SeqEvent.LATE
        if start_up or (is_hello and abs(delta) > self.window):
            self._restart(seq)
            return SeqEvent.RESTART
        if delta < 0:
            if -delta <= self.window:
                self.duplicates += 1
                return SeqEvent.DUPLICATE
            self.stale += 1
            return SeqEvent.STALE
        self.lost += delta - 1
        self.missing |= set(range(last + 1, absolute))
        self.last = absolute
        self._trim()
        return SeqEvent.GAP if delta > 1 else SeqEvent.IN_ORDER

    def skip_in_order(self, count: int) -> None:
        assert self.last is not None
        self.last += count
        self.repeated_start = False
        self._trim()


def _state(t: SequenceTracker) -> tuple[tuple[int, int, int, int, int, int | None], set[int]]:
    """The counters, and the unwrapped seqs the tracker holds missing (its bit i: the frame
    i + 1 before the newest)."""
    counters = (t.lost, t.late, t.duplicates, t.stale, t.restarts, t.last_seq)
    if t._last is None:
        return counters, set()
    return counters, {
        t._last - 1 - i for i in range(t._missing.bit_length()) if t._missing >> i & 1
    }


def _compare_with_reference(window: int, steps: list[tuple[str, int]], start: int) -> None:
    """Feed both trackers the frames ``steps`` describe, relative to a sender that starts at
    ``start``: the same event for each frame and the same state after it."""
    tracker, reference = SequenceTracker(window), _ReferenceTracker(window)
    span = 2 * window + 3  # gaps and late frames on both sides of the window's edges
    sender, sent = start, [start]
    assert tracker.observe(start) is reference.observe(start) is SeqEvent.FIRST
    for kind, p in steps:
        seq, hello = sender, False
        if kind == "next":
            seq = sender = (sender + 1) & 0xFFFF
        elif kind == "gap":
            seq = sender = (sender + 1 + p % span) & 0xFFFF
        elif kind == "behind":
            seq = (sender - p % span) & 0xFFFF
        elif kind == "again":  # a copy of any earlier frame
            seq = sent[p % len(sent)]
        elif kind == "random":
            seq = sender = p & 0xFFFF
        elif kind == "hello0":  # a start-up (or its copy)
            seq, hello = 0, True
            sender = 0 if p % 2 else sender
        elif kind == "hello":
            seq, hello = (sender + p % (2 * span) - span) & 0xFFFF, True
        else:  # "skip": a run in order, as the batch paths count it
            count = p % span
            tracker.skip_in_order(count)
            reference.skip_in_order(count)
            sender = (sender + count) & 0xFFFF
            assert _state(tracker) == (reference.counters(), reference.missing)
            continue
        sent.append(seq)
        assert tracker.observe(seq, hello) is reference.observe(seq, hello), (kind, seq)
        assert _state(tracker) == (reference.counters(), reference.missing), (kind, seq)
        assert tracker._last == reference.last


_STEP_KINDS = ["next", "gap", "behind", "again", "random", "hello0", "hello", "skip"]


@settings(max_examples=300, deadline=None)
@given(
    window=st.sampled_from([0, 1, 2, 5, 64, 1024]),
    start=st.one_of(st.integers(65500, 0xFFFF), st.integers(0, 0xFFFF)),
    steps=st.lists(
        st.tuples(
            st.sampled_from(_STEP_KINDS),
            st.integers(0, 0xFFFF),
        ),
        max_size=300,
    ),
)
def test_tracker_counts_like_the_reference_model(
    window: int, start: int, steps: list[tuple[str, int]]
) -> None:
    _compare_with_reference(window, steps, start)


def test_tracker_counts_like_the_reference_model_on_long_random_streams() -> None:
    """Mostly in order (wrapping several times) with every kind of trouble mixed in."""
    for seed, window in enumerate([3, 64, 1024]):
        rng = random.Random(seed)
        kinds = ["next"] * 12 + _STEP_KINDS
        steps = [(rng.choice(kinds), rng.randrange(65536)) for _ in range(4000)]
        _compare_with_reference(window, steps, rng.randrange(65536))


def _opcodes_per_frame(tracker: SequenceTracker, seqs: list[int]) -> list[int]:
    """Bytecode instructions the interpreter executes for each ``observe`` (callees too)."""
    counts: list[int] = []

    def trace(frame: Any, event: str, arg: Any) -> Any:
        frame.f_trace_opcodes = True
        if event == "opcode":
            counts[-1] += 1
        return trace

    previous = sys.gettrace()
    try:
        for seq in seqs:
            counts.append(0)
            sys.settrace(trace)
            tracker.observe(seq)
            sys.settrace(None)
    finally:
        sys.settrace(previous)
    return counts


def test_a_frame_costs_the_same_work_whatever_its_seq() -> None:
    """Random seqs (a forged or confused sender: a gap, a stale or late frame each time)
    cost a frame a bounded number of steps, as in-order ones do: one step per seq of the
    gap, as before, was ~20,000 steps (~600 us) a frame and blocked the event loop at
    1,000 frames/s. (~30 steps a frame in order, ~140 at most for random seqs.)"""
    rng = random.Random(7)
    seqs = [rng.randrange(65536) for _ in range(2000)]
    for window in (8, 1024, 65536):
        tracker = SequenceTracker(window)
        steps = _opcodes_per_frame(tracker, seqs)
        assert tracker.lost > 1_000_000, window  # the gaps were counted
        assert max(steps) <= 300, (window, max(steps))


def _state_bytes(tracker: SequenceTracker) -> int:
    """Memory held by the tracker's attributes (and by their items, for containers)."""
    total = 0
    for value in vars(tracker).values():
        total += sys.getsizeof(value)
        if isinstance(value, dict | set | list | tuple):
            total += sum(sys.getsizeof(item) for item in value)
    return total


def test_tracker_state_stays_one_bit_per_seq_of_the_window() -> None:
    rng = random.Random(3)
    for window in (64, 1024, 4096):
        tracker = SequenceTracker(window)
        for _ in range(100_000):
            tracker.observe(rng.randrange(65536), rng.random() < 0.001)
        tracker.observe((tracker.last_seq or 0) + 2 & 0xFFFF)  # a gap: bits held
        assert tracker._missing
        assert _state_bytes(tracker) <= 2 * window // 8 + 1024, window  # the bits, a mask
