"""Sequence accounting (loss, reordering, duplicates, restarts) and frame attribution."""

from __future__ import annotations

import random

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
