"""A consumer that falls behind (a control loop blocked for a while), against a real mosquitto.

The client's queue is bounded (``queue_size``) and drops its oldest messages when
full: a lost pose shows up as a gap, but a lost status would show up as nothing at
all (the retained status is not sent again), so a consumer that fell behind just
as the service went offline took it for online. Found by the integrator audit: a
consumer pausing 2 s with ``queue_size=30`` on a 30 Hz stream lost ~30 poses per
pause (reported as gaps) and would have lost an ``offline`` among them unseen.
"""

from __future__ import annotations

import asyncio

import aiomqtt

from tests.broker import MosquittoBroker
from tests.test_client_broker import (
    TOPICS,
    WAIT_S,
    client_for,
    connected,
    crafted_status,
    poses,
    publish,
    take,
)
from wmps_acq.client import Event, Gap, NewRun, WmpsClient
from wmps_acq.payloads import PosePayload, StatusPayload

#: The client's queue bound in these tests: far below what is published while it waits.
QUEUE_SIZE = 3


def _count_received(client: WmpsClient, n: int) -> asyncio.Event:
    """An event set once the client's connection task has queued `n` messages.

    The queue offers no event for its producer side, so its one entry point is
    wrapped: the test then knows every message is queued before it reads any.
    """
    done = asyncio.Event()
    enqueue = client._enqueue

    def counting(message: aiomqtt.Message) -> None:
        enqueue(message)
        if client.stats.received >= n:
            done.set()

    client._enqueue = counting  # type: ignore[method-assign]
    return done


async def _wait(event: asyncio.Event) -> None:
    async with asyncio.timeout(WAIT_S):
        await event.wait()


async def test_a_consumer_behind_the_stream_still_sees_the_offline_status(
    mosquitto: MosquittoBroker,
) -> None:
    offline = crafted_status(state="offline", reason="connection_lost")
    messages = [
        *poses("run-a", range(5)),
        (TOPICS.status, offline.to_json()),
        *poses("run-a", range(5, 10)),
    ]
    async with client_for(mosquitto, kinds=["pose", "status"], queue_size=QUEUE_SIZE) as client:
        queued = _count_received(client, len(messages))
        await connected(client)
        await publish(mosquitto, messages)  # the consumer reads nothing meanwhile
        await _wait(queued)
        events: list[Event] = await take(client.events(), QUEUE_SIZE + 1)  # gap: an event
    statuses = [e for e in events if isinstance(e, StatusPayload)]
    assert [(s.state, s.reason) for s in statuses] == [("offline", "connection_lost")]
    # the rest of the room went to the newest poses (the first seen: a baseline, no gap)
    assert [e.seq for e in events if isinstance(e, PosePayload)] == [8, 9]
    assert [e.first_seq for e in events if isinstance(e, NewRun)] == [8]
    assert client.stats.overflow == len(messages) - QUEUE_SIZE


async def test_poses_lost_to_overflow_are_reported_as_one_gap(mosquitto: MosquittoBroker) -> None:
    """Read, fall behind, read again: the poses dropped meanwhile are exactly the gap."""
    async with client_for(mosquitto, kinds=["pose"], queue_size=QUEUE_SIZE) as client:
        queued = _count_received(client, 11)
        await connected(client)
        await publish(mosquitto, poses("run-a", [0]))
        stream = client.events()
        await take(stream, 2)  # NewRun, pose 0
        await publish(mosquitto, poses("run-a", range(1, 11)))
        await _wait(queued)
        gap, *rest = await take(stream, QUEUE_SIZE + 1)
    assert isinstance(gap, Gap)
    assert (gap.expected_seq, gap.got_seq) == (1, 8)  # 1..7 dropped, 8, 9, 10 kept
    assert [e.seq for e in rest if isinstance(e, PosePayload)] == [8, 9, 10]
    assert client.stats.overflow == gap.missing == 7
