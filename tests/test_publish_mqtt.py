"""MqttPublisher against a real mosquitto: status, last will, QoS, overflow, stop.

The broker-outage acceptance test is in test_publish_outage.py.
"""

from __future__ import annotations

import asyncio
import logging
import os
import signal
import socket
import sys
from collections.abc import AsyncIterator
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import aiomqtt
import numpy as np
import pytest

from tests.broker import MosquittoBroker, Subscriber
from wmps_acq.client import WmpsClient
from wmps_acq.config import MqttConfig
from wmps_acq.demo.broker import free_tcp_port
from wmps_acq.payloads import HealthPayload, PosePayload, StatusPayload, new_run_id
from wmps_acq.publish import MqttPublisher, Topics
from wmps_acq.publish.connection import make_client, paho_log

#: Bound on every wait for a message (s); the broker is local, so this only trips on bugs.
WAIT_S = 5.0

#: A stop() that flushes a few messages to a local broker needs far less.
STOP_S = 5.0


def mqtt_config(broker: MosquittoBroker, prefix: str, **overrides: Any) -> MqttConfig:
    """[mqtt] for the test broker, with fast reconnects."""
    fields: dict[str, Any] = {
        "host": broker.host,
        "port": broker.port,
        "topic_prefix": prefix,
        "qos": 1,
        "reconnect_min_s": 0.05,
        "reconnect_max_s": 0.25,
        "keepalive_s": 5,
    }
    fields.update(overrides)
    return MqttConfig(**fields)


def pose(run_id: str, seq: int, name: str = "target") -> PosePayload:
    """A valid pose whose position encodes seq (so payloads differ)."""
    return PosePayload.from_rotation(
        np.eye(3),
        [float(seq), 0.0, 0.0],
        object=name,
        run_id=run_id,
        seq=seq,
        t=seq * 0.02,
        method="six_point",
        receivers=["1:1", "1:2", "1:3"],
        n_planes=6,
        rms_residual_mm=0.01,
        std_position_mm=[0.01, 0.01, 0.01],
        std_rotation_deg=[0.001, 0.001, 0.001],
        source="cycle",
    )


def status_of(message: aiomqtt.Message) -> StatusPayload:
    assert isinstance(message.payload, bytes)
    return StatusPayload.model_validate_json(message.payload)


def seq_of(message: aiomqtt.Message) -> int:
    assert isinstance(message.payload, bytes)
    return PosePayload.model_validate_json(message.payload).seq


async def next_status(sub: Subscriber, run_id: str, state: str) -> aiomqtt.Message:
    """Skip messages until a status of run `run_id` in `state` arrives."""
    async with asyncio.timeout(WAIT_S):
        while True:
            message = await sub.messages.get()
            if str(message.topic).endswith("/status"):
                status = status_of(message)
                if status.run_id == run_id and status.state == state:
                    return message


async def retained_status(broker: MosquittoBroker, topics: Topics) -> StatusPayload:
    """What a client connecting now is told about the service."""
    async with aiomqtt.Client(broker.host, broker.port) as client:
        await client.subscribe(topics.status, qos=1)
        async with asyncio.timeout(WAIT_S):
            message = await anext(aiter(client.messages))
    assert message.retain
    return status_of(message)


@pytest.fixture
async def publisher(mosquitto: MosquittoBroker) -> AsyncIterator[MqttPublisher]:
    pub = MqttPublisher(mqtt_config(mosquitto, "test/pub"), new_run_id())
    pub.start()
    async with asyncio.timeout(WAIT_S):
        await pub.wait_connected()
    yield pub
    await pub.stop(STOP_S)


async def test_online_status_is_retained_once_connected(
    mosquitto: MosquittoBroker, publisher: MqttPublisher
) -> None:
    status = await retained_status(mosquitto, publisher.topics)
    assert (status.state, status.reason) == ("online", "connected")
    assert status.run_id == publisher.run_id
    assert status.pid == os.getpid()
    assert status.topic_prefix == "test/pub"


async def test_clean_stop_leaves_offline_retained_and_flushes_the_outbox(
    mosquitto: MosquittoBroker,
) -> None:
    topics = Topics("test/stop")
    async with Subscriber(mosquitto, [topics.all_poses], client_id="stop-sub") as sub:
        pub = MqttPublisher(mqtt_config(mosquitto, topics.prefix), new_run_id())
        pub.start()
        for seq in range(50):  # queued before the connection is even up
            pub.publish_pose(pose(pub.run_id, seq))
        await pub.stop(STOP_S)
        seqs = [seq_of(await sub.get()) for _ in range(50)]
    assert seqs == list(range(50))
    status = await retained_status(mosquitto, topics)
    assert (status.state, status.reason) == ("offline", "shutdown")
    assert status.run_id == pub.run_id
    assert pub.stats().outbox_depth == 0
    assert pub.stats().published == 50
    assert not pub.connected
    assert not pub.running


PUBLISHER_PROCESS = """
import asyncio, sys
from wmps_acq.client import WmpsClient
from wmps_acq.config import MqttConfig
from wmps_acq.publish import MqttPublisher

async def main() -> None:
    host, port, prefix, run_id = sys.argv[1], int(sys.argv[2]), sys.argv[3], sys.argv[4]
    pub = MqttPublisher(MqttConfig(host=host, port=port, topic_prefix=prefix), run_id)
    pub.start()
    await pub.wait_connected()
    print("connected", flush=True)
    await asyncio.Event().wait()

asyncio.run(main())
"""


async def test_last_will_says_offline_when_the_publisher_process_dies(
    mosquitto: MosquittoBroker,
) -> None:
    topics = Topics("test/will")
    run_id = new_run_id()
    async with Subscriber(mosquitto, [topics.status], client_id="will-sub") as sub:
        proc = await asyncio.create_subprocess_exec(
            sys.executable,
            "-c",
            PUBLISHER_PROCESS,
            mosquitto.host,
            str(mosquitto.port),
            topics.prefix,
            run_id,
            stdout=asyncio.subprocess.PIPE,
        )
        try:
            assert proc.stdout is not None
            async with asyncio.timeout(3 * WAIT_S):  # includes the interpreter's imports
                assert await proc.stdout.readline() == b"connected\n"
            online = await next_status(sub, run_id, "online")
            assert status_of(online).reason == "connected"
            proc.send_signal(signal.SIGKILL)  # no DISCONNECT: the broker sends the will
            will = await next_status(sub, run_id, "offline")
        finally:
            if proc.returncode is None:
                proc.kill()
            await proc.wait()
    assert status_of(will).reason == "connection_lost"
    retained = await retained_status(mosquitto, topics)
    assert (retained.state, retained.run_id) == ("offline", run_id)


async def test_qos0_poses_arrive_in_order(mosquitto: MosquittoBroker) -> None:
    topics = Topics("test/qos0")
    async with Subscriber(mosquitto, [topics.pose("a")], client_id="qos0-sub") as sub:
        pub = MqttPublisher(mqtt_config(mosquitto, topics.prefix, qos=0), new_run_id())
        pub.start()
        await asyncio.wait_for(pub.wait_connected(), WAIT_S)
        for seq in range(20):
            pub.publish_pose(pose(pub.run_id, seq, name="a"))
        messages = [await sub.get() for _ in range(20)]
        await pub.stop(STOP_S)
    assert [m.qos for m in messages] == [0] * 20  # granted min(pub QoS, sub QoS)
    seqs = [seq_of(m) for m in messages]
    assert seqs == list(range(20))


async def test_outbox_overflow_drops_the_oldest_and_counts(mosquitto: MosquittoBroker) -> None:
    """Broker away: 30 poses into an outbox of 10; the newest 10 arrive, 20 counted dropped."""
    topics = Topics("test/overflow")
    async with Subscriber(mosquitto, [topics.all_poses], client_id="overflow-sub") as sub:
        mosquitto.stop()  # a clean stop saves the subscriber's session
        pub = MqttPublisher(mqtt_config(mosquitto, topics.prefix, outbox_size=10), new_run_id())
        pub.start()
        for seq in range(30):
            pub.publish_pose(pose(pub.run_id, seq))
        assert pub.stats().dropped == 20
        assert pub.stats().outbox_depth == 10
        await mosquitto.start_async()
        got = [seq_of(await sub.get()) for _ in range(10)]
        await pub.stop(STOP_S)
    assert got == list(range(20, 30))
    assert pub.stats().published == 10


async def test_health_reports_waiting_during_an_outage_are_conflated(
    mosquitto: MosquittoBroker,
) -> None:
    topics = Topics("test/health")
    async with Subscriber(mosquitto, [topics.health, topics.status], client_id="health-sub") as sub:
        mosquitto.stop()  # a clean stop saves the subscriber's session
        pub = MqttPublisher(mqtt_config(mosquitto, topics.prefix), new_run_id())
        pub.start()
        for frames in (1, 2, 3):
            pub.publish_health(health(pub, frames))
        assert pub.stats().outbox_depth == 1
        await mosquitto.start_async()
        await pub.stop(STOP_S)
        before_offline: list[aiomqtt.Message] = []
        async with asyncio.timeout(WAIT_S):
            while True:  # everything sent before the offline status arrives before it
                message = await sub.messages.get()
                if message.topic.matches(topics.status) and status_of(message).state == "offline":
                    break
                before_offline.append(message)
    reports = [m for m in before_offline if m.topic.matches(topics.health)]
    assert len(reports) == 1
    assert isinstance(reports[0].payload, bytes)
    assert HealthPayload.model_validate_json(reports[0].payload).frames == 3


def health(pub: MqttPublisher, frames: int) -> HealthPayload:
    return HealthPayload(
        run_id=pub.run_id,
        time=datetime.now(UTC),
        uptime_s=1.0,
        frames=frames,
        crc_errors=0,
        lost_frames=0,
        mqtt=pub.stats(),
    )


async def test_stop_gives_up_in_time_when_no_broker_is_reachable() -> None:
    config = MqttConfig(
        host="127.0.0.1",
        port=free_tcp_port(),
        topic_prefix="test/none",
        reconnect_min_s=0.05,
        reconnect_max_s=0.1,
    )
    pub = MqttPublisher(config, new_run_id())
    pub.start()
    pub.publish_pose(pose(pub.run_id, 0))
    async with asyncio.timeout(2.0):
        await pub.stop(1.0)
    assert pub.stats().publish_errors >= 1
    assert pub.stats().outbox_depth == 1  # undelivered, and still counted


async def test_stop_during_backoff_connects_at_once_to_leave_offline(
    mosquitto: MosquittoBroker,
) -> None:
    """The broker came back while the publisher waits out a long backoff: stop() must not wait."""
    topics = Topics("test/backoff-stop")
    config = mqtt_config(mosquitto, topics.prefix, reconnect_min_s=20.0, reconnect_max_s=20.0)
    pub = MqttPublisher(config, new_run_id())
    pub.start()
    await asyncio.wait_for(pub.wait_connected(), WAIT_S)
    await mosquitto.saved()
    mosquitto.kill()  # a crash: no will is sent, the saved retained "online" comes back
    await asyncio.wait_for(pub.wait_disconnected(), WAIT_S)
    await mosquitto.start_async()
    async with Subscriber(mosquitto, [topics.status], client_id="backoff-sub") as sub:
        assert status_of(await sub.get()).state == "online"  # the stale retained one
        async with asyncio.timeout(WAIT_S):  # far less than the >= 10 s backoff
            await pub.stop(STOP_S)
        assert status_of(await sub.get()).state == "offline"  # straight, no online blink
    status = await retained_status(mosquitto, topics)
    assert (status.state, status.reason, status.run_id) == ("offline", "shutdown", pub.run_id)
    assert not pub.running


async def test_a_stale_last_will_arriving_after_online_is_repaired(
    mosquitto: MosquittoBroker, publisher: MqttPublisher
) -> None:
    """The broker may deliver the will of an earlier, half-open connection after our online."""
    topics = publisher.topics
    async with Subscriber(mosquitto, [topics.status], client_id="stale-sub") as sub:
        await next_status(sub, publisher.run_id, "online")  # the retained one
        stale = StatusPayload(
            state="offline",
            reason="connection_lost",
            run_id="crashed-predecessor",
            version="0.1.0",
            started=datetime(2026, 1, 1, tzinfo=UTC),
            host="cell-pc",
            pid=1,
            topic_prefix=topics.prefix,
        )
        async with aiomqtt.Client(mosquitto.host, mosquitto.port) as other:
            await other.publish(topics.status, stale.to_json(), qos=1, retain=True)
        await next_status(sub, "crashed-predecessor", "offline")
        await next_status(sub, publisher.run_id, "online")
    status = await retained_status(mosquitto, topics)
    assert (status.state, status.run_id) == ("online", publisher.run_id)


def test_paho_errors_reach_the_log_as_warnings(caplog: pytest.LogCaptureFixture) -> None:
    """paho reports each reset connection at ERROR; the outage is ours to log (once)."""
    with caplog.at_level(logging.DEBUG, logger="wmps_acq.publish.paho"):
        paho_log.error("failed to receive on socket: %s", "[Errno 104] Connection reset by peer")
        paho_log.info("Sending CONNECT")
    assert [(r.levelname, r.levelno) for r in caplog.records] == [
        ("WARNING", logging.WARNING),
        ("INFO", logging.INFO),
    ]


async def test_the_service_and_client_sockets_send_small_messages_at_once(
    mosquitto: MosquittoBroker,
) -> None:
    """Nagle's algorithm is off on the service's and the client library's MQTT sockets
    (paho leaves it on: a pose then waits behind the broker's delayed ACK of the one
    before), and on the brokers this project ships a configuration for."""
    config = mqtt_config(mosquitto, "test/nodelay")
    will = aiomqtt.Will("test/nodelay/status", b"offline", qos=1, retain=True)
    app = WmpsClient(mosquitto.host, port=mosquitto.port, topic_prefix="test")
    async with make_client(config, will, None, 8) as service, app._client() as client:
        for connected in (service, client):
            sock = connected._client.socket()  # paho's connected socket
            assert isinstance(sock, socket.socket)
            assert sock.getsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY) != 0
    shipped = Path(__file__).parent.parent / "deploy" / "mosquitto" / "wmps-acq.conf"
    assert "set_tcp_nodelay true" in shipped.read_text().splitlines()
