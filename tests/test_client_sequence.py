"""SequenceTracker: duplicates, gaps, late arrivals and new runs by (run_id, seq)."""

from __future__ import annotations

from hypothesis import given
from hypothesis import strategies as st

from wmps_acq.client import Gap, NewRun, SequenceTracker, TopicParser, Verdict
from wmps_acq.client.sequence import MAX_MISSING_RANGES, MAX_RUNS_PER_STREAM


def verdicts(tracker: SequenceTracker, seqs: list[int], run_id: str = "a") -> list[Verdict]:
    return [tracker.observe("pose", "target", run_id, s).verdict for s in seqs]


def test_in_order_stream_is_first_then_next() -> None:
    tracker = SequenceTracker()
    first = tracker.observe("pose", "target", "a", 7)
    assert first.verdict is Verdict.FIRST
    assert first.event == NewRun("pose", "target", "a", 7, None)
    assert verdicts(tracker, [8, 9, 10]) == [Verdict.NEXT] * 3
    assert tracker.last_seq("pose", "target") == ("a", 10)


def test_repeat_is_a_duplicate_and_not_delivered() -> None:
    tracker = SequenceTracker()
    assert verdicts(tracker, [0, 1, 1, 0, 2]) == [
        Verdict.FIRST,
        Verdict.NEXT,
        Verdict.DUPLICATE,
        Verdict.DUPLICATE,
        Verdict.NEXT,
    ]
    assert not tracker.observe("pose", "target", "a", 2).deliver


def test_skipped_seqs_are_a_gap_with_the_missing_range() -> None:
    tracker = SequenceTracker()
    verdicts(tracker, [0, 1, 2])
    seen = tracker.observe("pose", "target", "a", 6)
    assert seen.verdict is Verdict.GAP
    assert seen.event == Gap("pose", "target", "a", expected_seq=3, got_seq=6)
    assert isinstance(seen.event, Gap)
    assert seen.event.missing == 3
    assert tracker.missing("pose", "target") == 3


def test_a_missing_seq_arriving_late_is_delivered_once() -> None:
    tracker = SequenceTracker()
    verdicts(tracker, [0, 5])  # 1..4 missing
    assert verdicts(tracker, [3, 3, 1, 4, 2, 2]) == [
        Verdict.LATE,
        Verdict.DUPLICATE,
        Verdict.LATE,
        Verdict.LATE,
        Verdict.LATE,
        Verdict.DUPLICATE,
    ]
    assert tracker.missing("pose", "target") == 0


def test_new_run_id_starts_a_new_sequence_not_a_gap() -> None:
    tracker = SequenceTracker()
    verdicts(tracker, [0, 1, 2, 3])
    seen = tracker.observe("pose", "target", "b", 0)
    assert seen.verdict is Verdict.FIRST
    assert seen.event == NewRun("pose", "target", "b", 0, previous_run_id="a")
    assert verdicts(tracker, [1, 2], run_id="b") == [Verdict.NEXT, Verdict.NEXT]


def test_a_late_message_of_an_earlier_run_is_checked_against_that_run() -> None:
    """A:9 arriving again after run B started is a repeat of run A, not a third
    restart; and it leaves B's baseline alone, so B's gap 1..2 is still seen."""
    tracker = SequenceTracker()
    seen = [
        tracker.observe("pose", "target", run_id, seq)
        for run_id, seq in [("A", 8), ("A", 9), ("B", 0), ("A", 9), ("B", 3), ("B", 0), ("A", 9)]
    ]
    assert [s.verdict for s in seen] == [
        Verdict.FIRST,
        Verdict.NEXT,
        Verdict.FIRST,
        Verdict.DUPLICATE,
        Verdict.GAP,
        Verdict.DUPLICATE,
        Verdict.DUPLICATE,
    ]
    assert seen[2].event == NewRun("pose", "target", "B", 0, previous_run_id="A")
    assert seen[4].event == Gap("pose", "target", "B", expected_seq=1, got_seq=3)
    assert tracker.last_seq("pose", "target") == ("B", 3)
    assert tracker.missing("pose", "target") == 2
    # The earlier run's own new messages are delivered, still without moving B.
    assert tracker.observe("pose", "target", "A", 10).verdict is Verdict.NEXT
    assert tracker.observe("pose", "target", "A", 12).event == Gap("pose", "target", "A", 11, 12)
    assert tracker.observe("pose", "target", "B", 4).verdict is Verdict.NEXT
    assert tracker.last_seq("pose", "target") == ("B", 4)


def test_runs_remembered_per_stream_are_bounded() -> None:
    tracker = SequenceTracker()
    runs = [f"run-{i}" for i in range(MAX_RUNS_PER_STREAM + 3)]
    for run_id in runs:
        assert tracker.observe("pose", "target", run_id, 0).verdict is Verdict.FIRST
    assert len(tracker._streams[("pose", "target")].runs) == MAX_RUNS_PER_STREAM
    for run_id in runs[-MAX_RUNS_PER_STREAM:]:  # remembered: repeats
        assert tracker.observe("pose", "target", run_id, 0).verdict is Verdict.DUPLICATE
    forgotten = tracker.observe("pose", "target", runs[0], 0)
    assert forgotten.event == NewRun("pose", "target", runs[0], 0, previous_run_id=runs[-1])
    assert len(tracker._streams[("pose", "target")].runs) == MAX_RUNS_PER_STREAM


@given(st.lists(st.tuples(st.sampled_from("abc"), st.integers(0, 30)), min_size=1, max_size=120))
def test_interleaved_runs_each_deliver_every_seq_once(messages: list[tuple[str, int]]) -> None:
    """Messages of a few runs mixed in any order: each run is checked on its own, so
    every distinct (run, seq) at or after that run's first seq is delivered once,
    and only a run's first message is a NewRun."""
    tracker = SequenceTracker()
    delivered: list[tuple[str, int]] = []
    new_runs: list[str] = []
    for run_id, seq in messages:
        seen = tracker.observe("pose", "target", run_id, seq)
        if seen.deliver:
            delivered.append((run_id, seq))
        if isinstance(seen.event, NewRun):
            new_runs.append(run_id)
    firsts: dict[str, int] = {}
    for run_id, seq in messages:
        firsts.setdefault(run_id, seq)
    assert new_runs == list(firsts)
    expected = {(r, s) for r, s in messages if s >= firsts[r]}
    assert sorted(delivered) == sorted(expected)


def test_streams_are_independent_per_kind_and_name() -> None:
    tracker = SequenceTracker()
    tracker.observe("pose", "target", "a", 10)
    assert tracker.observe("pose", "fixture", "a", 0).verdict is Verdict.FIRST
    assert tracker.observe("point", "target", "a", 3).verdict is Verdict.FIRST
    assert tracker.observe("pose", "target", "a", 11).verdict is Verdict.NEXT


def test_without_gap_tracking_skips_pass_but_duplicates_still_drop() -> None:
    tracker = SequenceTracker(track_gaps=False)
    assert verdicts(tracker, [0, 2, 5, 2, 5, 6]) == [
        Verdict.FIRST,
        Verdict.NEXT,
        Verdict.NEXT,
        Verdict.DUPLICATE,
        Verdict.DUPLICATE,
        Verdict.NEXT,
    ]


def test_without_gap_tracking_a_seq_never_seen_here_is_late_not_a_duplicate() -> None:
    """A shared-subscription member gets 0, 2, 5; then 3, which another member took
    but left without acknowledging, so the broker redelivers it here: never seen by
    this member, it must be delivered (once), not dropped as a repeat."""
    tracker = SequenceTracker(track_gaps=False)
    assert verdicts(tracker, [0, 2, 5, 3, 3, 1]) == [
        Verdict.FIRST,
        Verdict.NEXT,
        Verdict.NEXT,
        Verdict.LATE,
        Verdict.DUPLICATE,
        Verdict.LATE,
    ]
    assert tracker.observe("pose", "target", "a", 4).event is None  # never a Gap event


def test_missing_ranges_are_bounded() -> None:
    tracker = SequenceTracker()
    seqs = [2 * i for i in range(MAX_MISSING_RANGES + 10)]  # every odd seq missing
    verdicts(tracker, seqs)
    assert tracker.missing("pose", "target") == MAX_MISSING_RANGES
    assert tracker.observe("pose", "target", "a", 1).verdict is Verdict.DUPLICATE  # forgotten
    assert tracker.observe("pose", "target", "a", seqs[-1] - 1).verdict is Verdict.LATE


def test_missing_ranges_stay_bounded_when_late_arrivals_split_one_gap() -> None:
    """One big gap, then every other missing seq arrives late: each one splits a
    range, and the list must still keep to its bound (it grew to one range per
    late arrival, with a linear search in each)."""
    tracker = SequenceTracker()
    tracker.observe("pose", "target", "a", 0)
    tracker.observe("pose", "target", "a", 10_001)  # 1..10000 missing
    assert verdicts(tracker, list(range(2, 10_000, 2))) == [Verdict.LATE] * 4_999
    # 63 single seqs and [9999, 10001) left; every older one forgotten.
    assert tracker.missing("pose", "target") == MAX_MISSING_RANGES + 1
    ranges = tracker._streams[("pose", "target")].runs["a"].missing
    assert len(ranges) == MAX_MISSING_RANGES
    assert ranges[-1] == (9_999, 10_001)
    assert ranges == sorted(ranges)
    assert tracker.observe("pose", "target", "a", 9_999).verdict is Verdict.LATE
    assert tracker.observe("pose", "target", "a", 1).verdict is Verdict.DUPLICATE  # forgotten


@given(st.lists(st.integers(0, 40), min_size=1, max_size=80))
def test_each_seq_is_delivered_once_and_gaps_account_for_the_rest(seqs: list[int]) -> None:
    """Whatever the order: every distinct seq at or after the first one is delivered
    exactly once, and the gaps minus late arrivals are exactly the seqs never seen."""
    tracker = SequenceTracker()
    delivered: list[int] = []
    missing = late = 0
    for seq in seqs:
        seen = tracker.observe("pose", "target", "a", seq)
        if seen.deliver:
            delivered.append(seq)
        if isinstance(seen.event, Gap):
            missing += seen.event.missing
        late += seen.verdict is Verdict.LATE
    first = seqs[0]
    expected = {s for s in seqs if s >= first}
    assert sorted(delivered) == sorted(expected)
    top = max(seqs)
    never_seen = len(set(range(first, top + 1)) - set(seqs))
    assert missing - late == never_seen
    assert tracker.missing("pose", "target") == never_seen


def test_topic_parser_maps_topics_of_its_prefix_only() -> None:
    parser = TopicParser("plant/cell1")
    assert parser.parse("plant/cell1/objects/robot_7/pose") == ("pose", "robot_7")
    assert parser.parse("plant/cell1/points/probe-1") == ("point", "probe-1")
    assert parser.parse("plant/cell1/status") == ("status", "")
    assert parser.parse("plant/cell1/health") == ("health", "")
    assert parser.parse("plant/cell2/objects/robot_7/pose") is None
    assert parser.parse("plant/cell1/objects/a/b/pose") is None
    assert parser.parse("plant/cell1/objects/a b/pose") is None
    assert parser.parse("plantXcell1/status") is None
