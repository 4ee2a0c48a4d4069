"""A consumer restarted with a persistent session: what its predecessor lost must be a gap.

Found by the integrator audit: a consumer killed (-9) with pose 13770 taken from the
broker but not yet used, restarted on its persistent session, got 13771 onwards and
reported nothing: the new process had no baseline, so 13771 was one (docs/subscribers.md
promised the gap). `WmpsClient.resume` starts the checks from the (run_id, seq) the
predecessor used last.
"""

from __future__ import annotations

import pytest

from tests.broker import MosquittoBroker
from tests.test_client_broker import client_for, connected, poses, publish, seqs_of, take
from tests.test_integrator_slow_consumer import _count_received, _wait
from wmps_acq.client import Gap, NewRun, SequenceTracker, Verdict, WmpsClient

CLIENT_ID = "integrator-resume"


def _persistent(broker: MosquittoBroker) -> WmpsClient:
    return client_for(broker, client_id=CLIENT_ID, persistent=True, kinds=["pose"])


async def test_poses_left_in_a_dead_consumers_queue_are_a_gap_after_resume(
    mosquitto: MosquittoBroker,
) -> None:
    async with _persistent(mosquitto) as first:
        queued = _count_received(first, 4)
        await connected(first)
        await publish(mosquitto, poses("run-a", range(4)))
        await _wait(queued)  # all 4 acknowledged to the broker...
        used = seqs_of(await take(first.events(), 3))  # ...but only 0 and 1 used (+ NewRun)
    assert used == [("run-a", 0), ("run-a", 1)]
    await publish(mosquitto, poses("run-a", [4, 5]))  # queued by the broker meanwhile
    async with _persistent(mosquitto) as second:
        second.resume("pose", "target", *used[-1])
        await connected(second)
        gap, *rest = await take(second.events(), 3)
    assert isinstance(gap, Gap)
    assert (gap.run_id, gap.expected_seq, gap.got_seq) == ("run-a", 2, 4)  # 2, 3 died with it
    assert seqs_of(rest) == [("run-a", 4), ("run-a", 5)]
    assert second.stats.missing == 2


def test_a_resumed_stream_drops_what_was_used_and_knows_the_previous_run() -> None:
    tracker = SequenceTracker()
    tracker.resume("pose", "target", "run-a", 7)
    assert tracker.observe("pose", "target", "run-a", 7).verdict is Verdict.DUPLICATE
    assert tracker.observe("pose", "target", "run-a", 8).verdict is Verdict.NEXT
    restarted = tracker.observe("pose", "target", "run-b", 0)
    assert restarted.event == NewRun("pose", "target", "run-b", 0, "run-a")
    other = SequenceTracker()
    other.resume("point", "probe", "run-a", 3)
    assert other.observe("pose", "probe", "run-a", 9).verdict is Verdict.FIRST  # per kind


def test_resume_refuses_a_stream_already_seen_and_a_negative_seq() -> None:
    tracker = SequenceTracker()
    tracker.observe("pose", "target", "run-a", 0)
    with pytest.raises(ValueError, match="already tracked"):
        tracker.resume("pose", "target", "run-a", 5)
    with pytest.raises(ValueError, match="last_seq"):
        tracker.resume("pose", "other", "run-a", -1)
