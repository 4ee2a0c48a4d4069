"""MqttPublisher against a frozen mosquitto (SIGSTOP: the kernel still accepts and
buffers, nothing answers): stop() keeps its budget, failed attempts leave nothing open.
"""

from __future__ import annotations

import asyncio
import os

from tests.broker import MosquittoBroker, Subscriber
from tests.test_publish_mqtt import mqtt_config, status_of
from wmps_acq.payloads import StatusPayload, new_run_id
from wmps_acq.publish import MqttPublisher, Topics

#: stop()'s budget here; the client's own acknowledgement timeout (5 s) is longer, so a
#: stop that also waited for that would overrun the bound below.
STOP_BUDGET_S = 1.0
#: What stop() may take beyond its budget: the cancelled task's unwinding, not a wait.
STOP_SLACK_S = 2.0
#: Bigger than the socket buffers between client and frozen broker, many times over.
BACKLOG_BYTES = 64 << 20


def open_fds() -> int:
    return len(os.listdir("/proc/self/fd"))


async def test_stop_keeps_its_budget_when_the_frozen_broker_left_the_socket_full(
    mosquitto: MosquittoBroker,
) -> None:
    """QoS 0 to a broker that stopped reading: paho's queue and the socket buffer fill.
    After the budget, leaving the client queued a DISCONNECT behind all of it and waited
    the client's timeout (5 s) for its acknowledgement: stop took budget + 5 s, and the
    service overran systemd's TimeoutStopSec."""
    # keepalive_s long enough that paho's keepalive does not end the wait first
    config = mqtt_config(mosquitto, "test/frozen", qos=0, keepalive_s=30)
    publisher = MqttPublisher(config, new_run_id())
    publisher.start()
    await publisher.wait_connected()
    mosquitto.pause()
    try:
        chunk = bytes(60_000)
        for _ in range(BACKLOG_BYTES // len(chunk)):
            publisher.publish_encoded("pose", "target", chunk)
        async with asyncio.timeout(STOP_BUDGET_S + STOP_SLACK_S):
            await publisher.stop(STOP_BUDGET_S)
    finally:
        mosquitto.resume()
    assert not publisher.running
    assert publisher.stats().outbox_depth > 0  # undelivered, and counted as such


async def test_a_connection_attempt_the_frozen_broker_never_answered_leaves_nothing_open(
    mosquitto: MosquittoBroker,
) -> None:
    """The CONNACK did not come within the client's timeout; aiomqtt failed the attempt
    with its socket still open. On resume the broker served that CONNECT too, the next
    attempt took its session over, and subscribers saw its last will ('offline')."""
    topics = Topics("test/frozen-connect")
    run_id = new_run_id()
    # keepalive_s beyond the client's 5 s acknowledgement timeout: paho's own keepalive
    # would close the socket of a failed attempt (without a DISCONNECT) before aiomqtt
    # gives the attempt up
    config = mqtt_config(mosquitto, topics.prefix, keepalive_s=30)
    publisher = MqttPublisher(config, run_id)
    async with Subscriber(mosquitto, [topics.status], client_id="frozen-connect-sub") as sub:
        before = open_fds()
        mosquitto.pause()
        try:
            publisher.start()
            while publisher.publish_errors < 2:  # noqa: ASYNC110 - no event for a failure
                await asyncio.sleep(0.05)
            # the attempt under way holds one socket; the failed ones hold none
            assert open_fds() <= before + 1
        finally:
            mosquitto.resume()
        await publisher.wait_connected()
        statuses: list[StatusPayload] = []
        while not statuses or statuses[-1].state != "online":
            statuses.append(status_of(await sub.get()))
        await publisher.stop()
    assert [(s.state, s.run_id) for s in statuses] == [("online", run_id)]

