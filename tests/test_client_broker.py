"""WmpsClient against a real mosquitto: duplicates, gaps, new runs, invalid payloads,
persistent sessions, broker restarts and shared subscriptions.

Payloads are crafted and published with aiomqtt directly, so the test decides
exactly which (run_id, seq) the client sees.
"""

from __future__ import annotations

import asyncio
import json
from collections.abc import AsyncIterator, Sequence
from datetime import UTC, datetime
from typing import TypeVar

import aiomqtt
import numpy as np

from tests.broker import MosquittoBroker
from wmps_acq.client import Delivery, Event, Gap, NewRun, WmpsClient
from wmps_acq.payloads import PosePayload, StatusPayload
from wmps_acq.publish.topics import Topics

#: Bound on every wait for messages (s): the broker is local, so this only trips on bugs.
WAIT_S = 5.0


PREFIX = "test/cell"
TOPICS = Topics(PREFIX)


def crafted_pose(run_id: str, seq: int, name: str = "target", **fields: object) -> PosePayload:
    """A valid pose whose numbers encode seq, so every payload is distinct."""
    angle = np.radians(10.0 + seq)
    c, s = np.cos(angle), np.sin(angle)
    values: dict[str, object] = {
        "object": name,
        "run_id": run_id,
        "seq": seq,
        "t": 100.0 + 0.02 * seq,
        "method": "six_point",
        "receivers": ["1:1", "1:2", "1:3"],
        "n_planes": 6,
        "rms_residual_mm": 0.004,
        "std_position_mm": [0.011, 0.012, 0.013],
        "std_rotation_deg": [0.0021, 0.0022, 0.0023],
        "source": "cycle",
    } | fields
    R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return PosePayload.from_rotation(R, [1000.0 + seq, 2000.5, -300.25], **values)  # type: ignore[arg-type]


def crafted_status(**fields: object) -> StatusPayload:
    """An online status of run-a; `fields` override any field."""
    values: dict[str, object] = {
        "state": "online",
        "reason": "connected",
        "run_id": "run-a",
        "version": "1.2.3",
        "started": datetime(2026, 1, 2, 3, 4, 5, tzinfo=UTC),
        "host": "cell-pc",
        "pid": 4242,
        "topic_prefix": PREFIX,
    } | fields
    return StatusPayload.model_validate(values)


async def publish(broker: MosquittoBroker, messages: Sequence[tuple[str, bytes]]) -> None:
    """Publish (topic, payload) pairs at QoS 1, in order, from one connection."""
    async with aiomqtt.Client(broker.host, broker.port) as client:
        for topic, payload in messages:
            await client.publish(topic, payload, qos=1)


def poses(run_id: str, seqs: Sequence[int], name: str = "target") -> list[tuple[str, bytes]]:
    return [(TOPICS.pose(name), crafted_pose(run_id, s, name).to_json()) for s in seqs]


T = TypeVar("T")


async def take(stream: AsyncIterator[T], n: int) -> list[T]:
    """The next n items, or TimeoutError."""
    out: list[T] = []
    async with asyncio.timeout(WAIT_S):
        async for event in stream:
            out.append(event)
            if len(out) == n:
                break
    return out


def client_for(broker: MosquittoBroker, **kwargs: object) -> WmpsClient:
    """A client of `broker` under PREFIX that retries quickly; `kwargs` override anything."""
    retry: dict[str, object] = {"reconnect_min_s": 0.05, "reconnect_max_s": 0.2}
    return WmpsClient(broker.host, broker.port, topic_prefix=PREFIX, **(retry | kwargs))  # type: ignore[arg-type]


async def connected(client: WmpsClient) -> WmpsClient:
    async with asyncio.timeout(WAIT_S):
        await client.wait_connected()
    return client


def seqs_of(events: Sequence[Event]) -> list[tuple[str, int]]:
    return [(e.run_id, e.seq) for e in events if isinstance(e, PosePayload)]


async def test_duplicate_dropped_gap_reported_new_run_not_a_gap(
    mosquitto: MosquittoBroker,
) -> None:
    gaps: list[Gap] = []
    async with client_for(mosquitto, on_gap=gaps.append) as client:
        await connected(client)
        await publish(
            mosquitto,
            poses("run-a", [0, 1, 1, 2])  # seq 1 twice: a duplicate
            + poses("run-a", [0], name="fixture")  # another object: its own sequence
            + poses("run-a", [5, 6])  # 3 and 4 skipped: a gap
            + poses("run-b", [0, 1]),  # service restart: a new sequence
        )
        events = await take(client.events(), 12)
    assert seqs_of(events) == [
        ("run-a", 0),
        ("run-a", 1),
        ("run-a", 2),
        ("run-a", 0),
        ("run-a", 5),
        ("run-a", 6),
        ("run-b", 0),
        ("run-b", 1),
    ]
    poses_seen = [e for e in events if isinstance(e, PosePayload)]
    assert [p.object for p in poses_seen].count("fixture") == 1
    assert poses_seen[2].position_mm[0] == 1002.0  # the payload, not just its seq
    gap = Gap("pose", "target", "run-a", expected_seq=3, got_seq=5)
    assert gaps == [gap]
    assert events[events.index(gap) + 1] == poses_seen[4]  # the gap comes before its pose
    new_runs = [e for e in events if isinstance(e, NewRun)]
    assert new_runs == [
        NewRun("pose", "target", "run-a", 0, None),
        NewRun("pose", "fixture", "run-a", 0, None),
        NewRun("pose", "target", "run-b", 0, previous_run_id="run-a"),
    ]
    stats = client.stats
    assert (stats.received, stats.delivered, stats.duplicates) == (9, 8, 1)
    assert (stats.gaps, stats.missing, stats.new_runs, stats.invalid) == (1, 2, 3, 0)


async def test_invalid_payloads_are_counted_never_delivered(mosquitto: MosquittoBroker) -> None:
    good = crafted_pose("run-a", 0)
    bad_rotation = good.model_dump(mode="json") | {"rotation": [[2, 0, 0], [0, 1, 0], [0, 0, 1]]}
    async with client_for(mosquitto) as client:
        await connected(client)
        await publish(
            mosquitto,
            [
                (TOPICS.pose("target"), b"not json"),
                (TOPICS.pose("target"), json.dumps(bad_rotation).encode()),
                (TOPICS.pose("other"), good.to_json()),  # topic and payload disagree
                (f"{PREFIX}/objects/bad.name/pose", good.to_json()),  # not an object name
                (TOPICS.pose("target"), good.to_json()),
            ],
        )
        events = await take(client.poses(), 1)
    assert events == [good]
    assert (client.stats.invalid, client.stats.ignored, client.stats.delivered) == (3, 1, 1)


async def test_poses_filter_by_object_and_status_is_typed(mosquitto: MosquittoBroker) -> None:
    status = crafted_status()
    async with aiomqtt.Client(mosquitto.host, mosquitto.port) as pub:
        await pub.publish(TOPICS.status, status.to_json(), qos=1, retain=True)
    async with client_for(mosquitto, objects=["fixture"]) as client:
        assert client.subscriptions()[0] == f"{PREFIX}/objects/fixture/pose"
        await connected(client)
        await publish(mosquitto, poses("run-a", [0, 1]) + poses("run-a", [0, 1], name="fixture"))
        events = await take(client.events(), 4)  # retained status, NewRun, 2 poses
    assert events[0] == status
    assert seqs_of(events) == [("run-a", 0), ("run-a", 1)]
    assert {e.object for e in events if isinstance(e, PosePayload)} == {"fixture"}


async def test_persistent_session_gets_poses_published_while_it_was_away(
    mosquitto: MosquittoBroker,
) -> None:
    def persistent() -> WmpsClient:
        return client_for(mosquitto, client_id="test-consumer", persistent=True, kinds=["pose"])

    async with persistent() as client:
        await connected(client)
        await publish(mosquitto, poses("run-a", [0, 1]))
        first = await take(client.poses(), 2)
    await publish(mosquitto, poses("run-a", [2, 3, 4]))  # nobody connected
    async with persistent() as client:
        await connected(client)
        later = await take(client.poses(), 3)
    assert seqs_of(first + later) == [("run-a", s) for s in range(5)]


async def test_reconnects_after_broker_crash_and_dedups_across_it(
    mosquitto: MosquittoBroker,
) -> None:
    async with client_for(mosquitto, kinds=["pose"]) as client:
        await connected(client)
        await publish(mosquitto, poses("run-a", [0, 1]))
        stream = client.poses()
        before = await take(stream, 2)
        mosquitto.kill()
        await mosquitto.start_async()
        async with asyncio.timeout(WAIT_S):
            await client.wait_disconnected()
            await client.wait_connected()  # the task reconnects on its own
        assert client.stats.connections == 2
        # A publisher resending after the outage: 1 again (duplicate), then 2, 3.
        await publish(mosquitto, poses("run-a", [1, 2, 3]))
        after = await take(stream, 2)
    assert seqs_of(before + after) == [("run-a", s) for s in range(4)]
    assert client.stats.duplicates == 1
    assert client.stats.connection_errors >= 1


async def test_shared_subscription_splits_the_stream_between_members(
    mosquitto: MosquittoBroker,
) -> None:
    n = 20
    members = [client_for(mosquitto, share_group="consumers", kinds=["pose"]) for _ in range(2)]
    got: list[list[int]] = [[], []]

    async def collect(i: int, stream: AsyncIterator[Delivery]) -> None:
        async for delivery in stream:
            if isinstance(delivery.event, PosePayload):
                got[i].append(delivery.event.seq)
                if sum(map(len, got)) == n:
                    return

    async with members[0] as a, members[1] as b:
        assert a.subscriptions() == [f"$share/consumers/{PREFIX}/objects/+/pose"]
        await connected(a)
        await connected(b)
        await publish(mosquitto, poses("run-a", range(n)))
        async with asyncio.timeout(WAIT_S), asyncio.TaskGroup() as tg:
            tasks = [tg.create_task(collect(i, m.deliveries())) for i, m in enumerate((a, b))]
            await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
            for task in tasks:
                task.cancel()
    assert sorted(got[0] + got[1]) == list(range(n))  # each pose to exactly one member
    assert got[0]
    assert got[1]
    assert a.stats.gaps == b.stats.gaps == 0  # a share is not a loss


async def test_connects_once_a_broker_down_at_start_comes_up(mosquitto: MosquittoBroker) -> None:
    mosquitto.kill()
    async with client_for(mosquitto, kinds=["pose"]) as client:
        await mosquitto.start_async()
        await connected(client)
        await publish(mosquitto, poses("run-a", [0]))
        (pose,) = await take(client.poses(), 1)
    assert pose.seq == 0
    assert client.stats.connections == 1


async def test_keepalive_0_means_no_keepalive_and_still_connects(
    mosquitto: MosquittoBroker,
) -> None:
    """keepalive_s=0 (no keepalive) made the connect timeout 0 too: never connected."""
    async with client_for(mosquitto, kinds=["pose"], keepalive_s=0) as client:
        await connected(client)
        await publish(mosquitto, poses("run-a", [0]))
        (pose,) = await take(client.poses(), 1)
    assert pose.seq == 0
