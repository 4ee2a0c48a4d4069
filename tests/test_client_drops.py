"""WmpsClient connections that drop at awkward moments, against a real mosquitto.

- The broker dies between the SUBSCRIBE and its acknowledgement (a window of one
  round trip after every connect, the moment a broker restart hits when many
  subscribers reconnect): aiomqtt fails no pending call then, so the client sat
  out keepalive_s before it tried again, receiving nothing.
- Two consumers sharing a client id take each other's session over at every
  connect: the backoff started over at every acknowledged subscription, so both
  reconnected at reconnect_min_s for ever, each cycle logging two lines.
"""

from __future__ import annotations

import asyncio
import logging
from typing import Any

import aiomqtt
import pytest

from tests.broker import MosquittoBroker
from tests.test_client_broker import client_for, poses, publish, take

#: Far longer than the test: a loss must be noticed by the connection, not by keepalive.
KEEPALIVE_S = 120
#: How long two consumers sharing a client id are watched (s).
TAKEOVER_WATCH_S = 4.0


async def test_a_broker_lost_before_it_acknowledged_the_subscription_is_noticed_at_once(
    mosquitto: MosquittoBroker, monkeypatch: pytest.MonkeyPatch
) -> None:
    killed = asyncio.Event()
    subscribe = aiomqtt.Client.subscribe

    async def dying_broker(self: aiomqtt.Client, topic: Any, *a: Any, **k: Any) -> Any:
        if killed.is_set():
            return await subscribe(self, topic, *a, **k)
        mosquitto.pause()  # it will not answer this SUBSCRIBE
        sent = asyncio.ensure_future(subscribe(self, topic, *a, **k))
        mosquitto.kill()
        killed.set()
        return await sent

    monkeypatch.setattr(aiomqtt.Client, "subscribe", dying_broker)
    async with client_for(mosquitto, kinds=["pose"], keepalive_s=KEEPALIVE_S) as client:
        await killed.wait()
        await mosquitto.start_async()
        async with asyncio.timeout(10):  # was keepalive_s (120 s) before
            await client.wait_connected()
        await publish(mosquitto, poses("run-a", [0]))
        (pose,) = await take(client.poses(), 1)
    assert pose.seq == 0
    assert (client.stats.connections, client.stats.connection_errors) == (1, 1)


async def test_two_consumers_sharing_a_client_id_back_off_and_log_once(
    mosquitto: MosquittoBroker, caplog: pytest.LogCaptureFixture
) -> None:
    """Each connection takes the other's over (MQTT's rule for one client id): the
    backoff must grow to reconnect_max_s, and each side log the trouble a few times,
    not twice per takeover."""
    twins = [
        client_for(mosquitto, client_id="consumer-twin", persistent=True, reconnect_max_s=2.0)
        for _ in range(2)
    ]
    with caplog.at_level(logging.INFO, logger="wmps_acq.client.subscriber"):
        async with twins[0], twins[1]:
            await asyncio.sleep(TAKEOVER_WATCH_S)  # the measurement window, not a wait
    connections = [c.stats.connections for c in twins]
    # a growing backoff (0.05, 0.1, ... 2 s, jittered): ~7 attempts in 4 s, each; one that
    # started over at every acknowledged subscription made 25-30
    assert all(n <= 10 for n in connections), connections
    assert sum(c.stats.connection_errors for c in twins) >= 2  # they did take each other over
    messages = [r.getMessage() for r in caplog.records]
    for kind in ("lost or refused", "restored after", "after it was made"):
        assert sum(kind in m for m in messages) <= 2 * len(twins), (kind, messages)
    assert any("consumer-twin" in m for m in messages)  # the hint names the client id
