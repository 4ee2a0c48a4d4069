"""Connections that drop at awkward moments, against a real mosquitto.

- The broker dies between the retained "online" PUBLISH and its acknowledgement
  (a window of one round trip after every connect): aiomqtt fails no pending
  call then, so before the watcher ran from the connection's start, the
  publisher sat out keepalive_s, publishing nothing, and a clean stop in that
  time left the retained status "online" for a stopped service.
- A broker that accepts and then drops the connection (another client took
  over the client id): the backoff used to start over at every accepted
  connection, so both clients reconnected at reconnect_min_s forever and each
  cycle logged two lines.
"""

from __future__ import annotations

import asyncio
import logging
from typing import Any

import aiomqtt
import pytest

from tests.broker import MosquittoBroker
from tests.test_publish_mqtt import STOP_S, mqtt_config, retained_status
from wmps_acq.payloads import new_run_id
from wmps_acq.publish import MqttPublisher, Topics

#: Far longer than the test: a loss must be noticed by the connection, not by keepalive.
KEEPALIVE_S = 120
#: How long two publishers sharing a client id are watched (s).
TAKEOVER_WATCH_S = 4.0


async def test_a_broker_lost_before_it_acknowledged_online_is_noticed_at_once(
    mosquitto: MosquittoBroker, monkeypatch: pytest.MonkeyPatch
) -> None:
    topics = Topics("test/drop-online")
    killed = asyncio.Event()
    publish = aiomqtt.Client.publish

    async def dying_broker(self: aiomqtt.Client, topic: str, payload: Any = None, *a: Any,
                           **k: Any) -> None:  # fmt: skip
        if topic == topics.status and b'"online"' in payload and not killed.is_set():
            mosquitto.pause()  # it will not answer this PUBLISH
            sent = asyncio.ensure_future(publish(self, topic, payload, *a, **k))
            mosquitto.kill()
            killed.set()
            await sent
            return
        await publish(self, topic, payload, *a, **k)

    monkeypatch.setattr(aiomqtt.Client, "publish", dying_broker)
    config = mqtt_config(mosquitto, topics.prefix, keepalive_s=KEEPALIVE_S)
    pub = MqttPublisher(config, new_run_id())
    pub.start()
    try:
        await killed.wait()
        await mosquitto.start_async()
        async with asyncio.timeout(10):  # was keepalive_s (120 s) before
            await pub.wait_connected()
        assert pub.reconnects == 1
    finally:
        await pub.stop(STOP_S)
    status = await retained_status(mosquitto, topics)
    assert (status.state, status.reason, status.run_id) == ("offline", "shutdown", pub.run_id)


async def test_two_publishers_sharing_a_client_id_back_off_and_log_once(
    mosquitto: MosquittoBroker, caplog: pytest.LogCaptureFixture
) -> None:
    """Each connection takes the other's over (MQTT's rule for one client id): the
    backoff must grow to reconnect_max_s, and each side log the trouble a few times,
    not twice per takeover."""
    config = mqtt_config(
        mosquitto, "test/takeover", client_id="wmps-twin", reconnect_min_s=0.05,
        reconnect_max_s=2.0,
    )  # fmt: skip
    twins = [MqttPublisher(config, new_run_id()) for _ in range(2)]
    with caplog.at_level(logging.INFO, logger="wmps_acq.publish.mqtt"):
        for pub in twins:
            pub.start()
        try:
            await asyncio.sleep(TAKEOVER_WATCH_S)  # the measurement window, not a wait
        finally:
            for pub in twins:
                await pub.stop(STOP_S)
    # a growing backoff (0.05, 0.1, ... 2 s, jittered): ~7 attempts in 4 s, each; a backoff
    # that starts over at every accepted connection made 40-50
    assert all(pub.reconnects <= 10 for pub in twins), [pub.reconnects for pub in twins]
    assert sum(pub.reconnects for pub in twins) >= 2  # they did take each other over
    messages = [r.getMessage() for r in caplog.records]
    for kind in ("lost or refused", "restored after", "after it was made"):
        assert sum(kind in m for m in messages) <= 2 * len(twins), (kind, messages)
    # the takeover named as the likely cause, with the id both use
    assert any("after it was made" in m and "'wmps-twin'" in m for m in messages), messages
