"""A message the broker will not take must not hold up the ones behind it.

mosquitto closes the connection of a client that sends a packet over its
``max_packet_size`` (no PUBACK, no error code in MQTT 3.1.1). Requeued and resent
first on every new connection, such a message took each of them down: nothing
after it was delivered for the rest of the run (until a full outbox dropped it),
and every loss published the last will.
"""

from __future__ import annotations

import asyncio
import logging
from collections.abc import Iterator
from pathlib import Path

import pytest

from tests.broker import MosquittoBroker, Subscriber
from tests.test_publish_mqtt import mqtt_config, pose
from wmps_acq.payloads import PosePayload, new_run_id
from wmps_acq.publish import MqttPublisher, Topics
from wmps_acq.publish.outbox import MAX_STRIKES

#: The broker's limit here, and a payload over it.
MAX_PACKET_BYTES = 4000
OVERSIZED_BYTES = 2 * MAX_PACKET_BYTES
#: Poses queued before and after the oversized message.
N_BEFORE, N_AFTER = 40, 40


@pytest.fixture
def small_packet_broker(tmp_path: Path) -> Iterator[MosquittoBroker]:
    limit = f"max_packet_size {MAX_PACKET_BYTES}\n"
    broker = MosquittoBroker(tmp_path / "mosquitto", extra_config=limit)
    broker.start()
    try:
        yield broker
    finally:
        broker.kill()


async def test_a_message_over_the_brokers_limit_is_given_up_and_the_rest_arrive(
    small_packet_broker: MosquittoBroker, caplog: pytest.LogCaptureFixture
) -> None:
    topics = Topics("test/oversized")
    run_id = new_run_id()
    publisher = MqttPublisher(mqtt_config(small_packet_broker, topics.prefix, qos=1), run_id)
    seqs: set[int] = set()
    caplog.set_level(logging.WARNING, logger="wmps_acq.publish.mqtt")
    async with Subscriber(
        small_packet_broker, [topics.pose("target")], client_id="oversized-sub"
    ) as sub:
        publisher.start()
        await publisher.wait_connected()
        for seq in range(N_BEFORE):
            publisher.publish_pose(pose(run_id, seq))
        publisher.publish_encoded("pose", "big", bytes(OVERSIZED_BYTES))
        for seq in range(N_BEFORE, N_BEFORE + N_AFTER):
            publisher.publish_pose(pose(run_id, seq))
        async with asyncio.timeout(20.0):
            while len(seqs) < N_BEFORE + N_AFTER:
                message = await sub.messages.get()
                assert isinstance(message.payload, bytes)
                seqs.add(PosePayload.model_validate_json(message.payload).seq)
            await publisher.outbox.wait_empty()
        stats = publisher.stats()
        await publisher.stop()
    assert seqs == set(range(N_BEFORE + N_AFTER))
    assert stats.rejected == 1
    assert stats.dropped == 0
    # the first loss (many in flight), then one per strike with the message alone
    assert stats.reconnects == 1 + MAX_STRIKES
    assert any(
        "test/oversized/objects/big/pose" in r.getMessage() and "given up" in r.getMessage()
        for r in caplog.records
    )
