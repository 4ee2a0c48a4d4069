"""The test broker itself: a real mosquitto whose store survives a SIGKILL.

These pin the properties the publisher's acceptance tests rely on, so that a
failure there can be told apart from a broken test broker.
"""

from __future__ import annotations

import asyncio

import aiomqtt

from tests.broker import MosquittoBroker

#: Upper bound for any single wait on the broker (s).
WAIT_S = 5.0


async def test_retained_message_survives_sigkill_after_autosave(
    mosquitto: MosquittoBroker,
) -> None:
    async with aiomqtt.Client(mosquitto.host, mosquitto.port) as client:
        await client.publish("t/retained", b"kept", qos=1, retain=True)
    await mosquitto.saved()
    mosquitto.kill()
    assert not mosquitto.running
    await mosquitto.start_async()
    async with aiomqtt.Client(mosquitto.host, mosquitto.port) as client:
        await client.subscribe("t/#", qos=1)
        async with asyncio.timeout(WAIT_S):
            message = await anext(aiter(client.messages))
    assert message.retain
    assert message.payload == b"kept"


async def test_persistent_session_keeps_qos1_messages_while_subscriber_is_away(
    mosquitto: MosquittoBroker,
) -> None:
    """Same client id + clean_session False + QoS 1 on both sides: nothing is lost."""
    sub_id = "test-persistent-sub"
    async with aiomqtt.Client(
        mosquitto.host, mosquitto.port, identifier=sub_id, clean_session=False
    ) as sub:
        await sub.subscribe("t/q", qos=1)
    async with aiomqtt.Client(mosquitto.host, mosquitto.port) as pub:
        for i in range(5):
            await pub.publish("t/q", str(i).encode(), qos=1)
    async with aiomqtt.Client(
        mosquitto.host, mosquitto.port, identifier=sub_id, clean_session=False
    ) as sub:
        got: list[bytes] = []
        async with asyncio.timeout(WAIT_S):
            async for message in sub.messages:
                assert isinstance(message.payload, bytes)
                got.append(message.payload)
                if len(got) == 5:
                    break
    assert got == [b"0", b"1", b"2", b"3", b"4"]


def test_restart_after_kill_reuses_port_and_store(mosquitto: MosquittoBroker) -> None:
    port = mosquitto.port
    mosquitto.kill()
    mosquitto.start()
    assert mosquitto.running
    assert mosquitto.port == port
    mosquitto.restart()
    assert mosquitto.db_path.exists()  # a clean stop always writes the store
