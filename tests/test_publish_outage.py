"""Acceptance: broker outages mid-stream lose no pose.

Issue 5: "Broker killed for a few seconds mid-stream: the service stays up,
reconnects by itself, republishes online, and the queued poses arrive
(subscriber on a persistent QoS 1 session, broker with autosave_interval 1),
each exactly once by run_id/seq."

The subscriber here does what the contract asks of one: a persistent QoS 1
session that reconnects by itself, dropping duplicates by (run_id, seq). The
truth is the list of seqs that were enqueued.
"""

from __future__ import annotations

import asyncio
import logging
from collections import Counter

import pytest

from tests.broker import MosquittoBroker, Subscriber
from tests.test_publish_mqtt import mqtt_config, pose, status_of
from wmps_acq.payloads import PosePayload, new_run_id
from wmps_acq.publish import MqttPublisher, Topics

#: Poses enqueued before the kill, during the outage and after the restart.
N_BEFORE, N_DURING, N_AFTER = 150, 300, 150

#: Feeder pace (s between poses): 200 poses/s, a few objects at 50 Hz.
PACE_S = 0.005

#: Bound on each whole exchange (s); each takes a few seconds.
DEADLINE_S = 30.0


class PoseCollector:
    """Consumes a subscriber's messages: pose seqs of one run, and live online statuses."""

    def __init__(self, sub: Subscriber, topics: Topics, run_id: str, total: int) -> None:
        self.sub = sub
        self.topics = topics
        self.run_id = run_id
        self.total = total
        self.seqs: list[int] = []
        self.online_count = 0
        self.all_received = asyncio.Event()
        self.online = asyncio.Event()

    def arm_online(self) -> None:
        """From now on, `online` is set by the next online status of this run."""
        self.online.clear()

    async def run(self) -> None:
        while True:
            message = await self.sub.messages.get()
            if message.topic.matches(self.topics.status):
                status = status_of(message)
                if status.state == "online" and status.run_id == self.run_id:
                    self.online.set()
                continue
            assert isinstance(message.payload, bytes)
            payload = PosePayload.model_validate_json(message.payload)
            assert payload.run_id == self.run_id
            self.seqs.append(payload.seq)
            if len(set(self.seqs)) == self.total:
                self.all_received.set()

    def duplicates(self) -> int:
        """Messages received more than once (what a subscriber drops by run_id/seq)."""
        return sum(c - 1 for c in Counter(self.seqs).values())

    def assert_complete(self) -> None:
        """Every seq 0..total-1 arrived, nothing else."""
        assert sorted(set(self.seqs)) == list(range(self.total)), "gaps in the received seqs"


async def queue_while_frozen(broker: MosquittoBroker, publisher: MqttPublisher, n: int) -> None:
    """Connect the publisher, freeze the broker, then enqueue poses 0..n-1."""
    publisher.start()
    await publisher.wait_connected()
    broker.pause()
    for seq in range(n):
        publisher.publish_pose(pose(publisher.run_id, seq))


async def test_broker_killed_mid_stream_every_pose_arrives_once_without_gaps(
    mosquitto: MosquittoBroker, caplog: pytest.LogCaptureFixture
) -> None:
    topics = Topics("test/outage")
    run_id = new_run_id()
    total = N_BEFORE + N_DURING + N_AFTER
    reached = {n: asyncio.Event() for n in (N_BEFORE, N_BEFORE + N_DURING)}
    publisher = MqttPublisher(mqtt_config(mosquitto, topics.prefix, qos=1), run_id)

    async def feed() -> None:
        for seq in range(total):
            publisher.publish_pose(pose(run_id, seq))
            if seq + 1 in reached:
                reached[seq + 1].set()
            await asyncio.sleep(PACE_S)  # the data rate, not synchronisation

    caplog.set_level(logging.INFO, logger="wmps_acq.publish")
    async with (
        Subscriber(mosquitto, [topics.all_poses, topics.status], client_id="outage-sub") as sub,
        asyncio.timeout(DEADLINE_S),
        asyncio.TaskGroup() as tg,
    ):
        await mosquitto.saved()  # the subscriber's session must survive the SIGKILL
        collector = PoseCollector(sub, topics, run_id, total)
        collecting = tg.create_task(collector.run())
        publisher.start()
        await publisher.wait_connected()
        feeder = tg.create_task(feed())

        await reached[N_BEFORE].wait()
        mosquitto.kill()
        await publisher.wait_disconnected()
        await reached[N_BEFORE + N_DURING].wait()  # 1.5 s of outage at this pace
        assert publisher.stats().outbox_depth > 0
        collector.arm_online()
        await mosquitto.start_async()

        await feeder
        await collector.all_received.wait()
        await collector.online.wait()  # republished after the reconnect
        collecting.cancel()
        await publisher.stop()

    collector.assert_complete()
    stats = publisher.stats()
    assert (stats.reconnects, stats.dropped, stats.outbox_depth) == (1, 0, 0)
    assert stats.published >= total
    assert sub.connections >= 2  # the subscriber came back on its own too
    # At least once; only what was in flight at the kill may come twice.
    assert collector.duplicates() <= publisher.window
    assert not publisher.running
    # The outage is logged once when it starts and once when it ends, not per attempt.
    messages = [r.getMessage() for r in caplog.records if r.name == "wmps_acq.publish.mqtt"]
    assert sum("lost or refused" in m for m in messages) == 1, messages
    assert sum("restored after" in m for m in messages) == 1, messages
    assert not [r for r in caplog.records if r.levelno >= logging.ERROR]


async def test_messages_in_flight_when_the_broker_dies_are_resent(
    mosquitto: MosquittoBroker,
) -> None:
    """Freeze the broker so a full window is on the wire unacknowledged, then kill it.

    The frozen broker never read those messages, so after the restart each one
    must arrive exactly once, resent from the outbox by the new connection.
    """
    topics = Topics("test/inflight")
    run_id = new_run_id()
    total = 100
    publisher = MqttPublisher(mqtt_config(mosquitto, topics.prefix, qos=1), run_id)
    async with (
        Subscriber(mosquitto, [topics.all_poses, topics.status], client_id="inflight-sub") as sub,
        asyncio.timeout(DEADLINE_S),
        asyncio.TaskGroup() as tg,
    ):
        await mosquitto.saved()
        collector = PoseCollector(sub, topics, run_id, total)
        collecting = tg.create_task(collector.run())
        await queue_while_frozen(mosquitto, publisher, total)
        # Yield (no time passes) until the pump has put a full window on the wire.
        while publisher.outbox.in_flight < publisher.window:  # noqa: ASYNC110
            await asyncio.sleep(0)
        mosquitto.kill()
        await publisher.wait_disconnected()
        assert publisher.outbox.in_flight == 0
        assert publisher.outbox.waiting == total  # all back in the outbox, in order
        await mosquitto.start_async()
        await collector.all_received.wait()
        collecting.cancel()
        await publisher.stop()
    collector.assert_complete()
    assert collector.duplicates() == 0
    assert publisher.stats().published == total


async def test_hung_broker_is_detected_by_keepalive_and_nothing_is_lost(
    mosquitto: MosquittoBroker,
) -> None:
    """SIGSTOP: the TCP connection stays up but nothing answers; only keepalive notices.

    After SIGCONT the broker reads what the old connection had sent, so some
    poses arrive twice; the subscriber drops those by (run_id, seq).
    """
    topics = Topics("test/hung")
    run_id = new_run_id()
    total = 100
    config = mqtt_config(mosquitto, topics.prefix, qos=1, keepalive_s=1)
    publisher = MqttPublisher(config, run_id)
    async with (
        Subscriber(mosquitto, [topics.all_poses, topics.status], client_id="hung-sub") as sub,
        asyncio.timeout(DEADLINE_S),
        asyncio.TaskGroup() as tg,
    ):
        collector = PoseCollector(sub, topics, run_id, total)
        collecting = tg.create_task(collector.run())
        await queue_while_frozen(mosquitto, publisher, total)
        await publisher.wait_disconnected()  # keepalive: about 2 x keepalive_s
        collector.arm_online()
        mosquitto.resume()
        await collector.all_received.wait()
        await collector.online.wait()
        collecting.cancel()
        await publisher.stop()
    collector.assert_complete()
    assert publisher.stats().reconnects >= 1
    assert collector.duplicates() <= publisher.window
