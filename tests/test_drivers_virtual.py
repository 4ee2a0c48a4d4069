"""The in-process virtual transport and the transport registry."""

from __future__ import annotations

import asyncio
import threading
from types import SimpleNamespace

import pytest

from drivers import queued, virtual
from drivers.base import Arrival, LinkState, Transport, register_transport, transport_class
from drivers.virtual import VirtualTransport
from wmps_acq.errors import ConfigError
from wmps_acq.protocol import Heartbeat, Sweep, encode_message

TIMEOUT_S = 5.0


def frame(rev: int) -> bytes:
    return encode_message(Sweep(1, 0, 0, rev, 0, 1, 2, 3, 3, 0), rev)


async def test_stream_framing_reassembles_pieces() -> None:
    data = b"".join(frame(r) for r in range(4))
    async with VirtualTransport("v-stream", framing="stream") as t:
        for i in range(0, len(data), 7):
            assert virtual.send("v-stream", data[i : i + 7]) == 1
        revs: list[int] = []
        async with asyncio.timeout(TIMEOUT_S):
            while len(revs) < 4:
                arrival = await t.recv()
                assert arrival is not None
                revs += [m.revolution for m in arrival.messages]  # type: ignore[union-attr]
    assert revs == [0, 1, 2, 3]
    assert virtual.send("v-stream", b"x") == 0  # closed transports leave the channel


async def test_send_from_another_thread_is_delivered() -> None:
    async with VirtualTransport("v-thread") as t:
        sender = threading.Thread(
            target=lambda: [virtual.send("v-thread", frame(r)) for r in range(50)]
        )
        sender.start()
        await asyncio.to_thread(sender.join, TIMEOUT_S)
        got: list[Arrival] = []
        async with asyncio.timeout(TIMEOUT_S):
            while sum(len(a.messages) for a in got) < 50:
                arrival = await t.recv()
                assert arrival is not None
                got.append(arrival)
    revolutions = [m.revolution for a in got for m in a.messages]  # type: ignore[union-attr]
    assert revolutions == list(range(50))


async def test_datagrams_queued_together_form_one_arrival() -> None:
    async with VirtualTransport("v-coalesce") as t:
        for r in range(3):
            t.inject(frame(r), peer="a")
        t.inject(frame(9), peer="b")
        async with asyncio.timeout(TIMEOUT_S):
            first, second = await t.recv(), await t.recv()
    assert first is not None
    assert second is not None
    assert (first.peer, len(first.frames), second.peer, len(second.frames)) == ("a", 3, "b", 1)


async def test_a_heartbeat_starts_an_arrival_of_its_own_with_its_own_receive_time(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """A HEARTBEAT's receive time is a sample of its processor's clock against the host's
    (`assembler.host_clock`): merged into the arrival of a datagram queued before it, it
    took that one's time, up to a millisecond early (t_unix measured 0.76 ms early under
    load). The sweeps around it are still merged."""
    readings = iter([10.0, 10.0003, 10.0006, 10.0009])
    # the driver's receive stamps only (the event loop keeps the real clock)
    monkeypatch.setattr(queued, "time", SimpleNamespace(monotonic=lambda: next(readings)))
    beat = encode_message(Heartbeat(1, 123_456, 0, 0), 7)
    async with VirtualTransport("v-beat") as t:
        for data in (frame(0), frame(1), beat, frame(2)):
            t.inject(data, peer="a")
        async with asyncio.timeout(TIMEOUT_S):
            arrivals = [await t.recv(), await t.recv()]
        monkeypatch.undo()
    assert [(a.host_time_s, len(a.frames)) for a in arrivals if a is not None] == [
        (10.0, 2), (10.0006, 2)
    ]
    assert isinstance(arrivals[1].messages[0], Heartbeat)  # type: ignore[union-attr]


async def test_full_queue_drops_and_counts() -> None:
    async with VirtualTransport("v-full", queue_limit=3) as t:
        for r in range(5):
            t.inject(frame(r))
        await t.close()
        got = [a async for a in t]
    assert sum(len(a.frames) for a in got) == 3
    assert t.stats()["queue_drops"] == 2
    assert t.state is LinkState.CLOSED


def test_registry_lookup_and_plugins() -> None:
    assert transport_class("virtual") is VirtualTransport

    @register_transport
    class Carrier(VirtualTransport):
        kind = "pigeon"

    assert transport_class("pigeon") is Carrier
    assert transport_class("drivers.virtual:VirtualTransport") is VirtualTransport
    with pytest.raises(ConfigError, match="cannot load"):
        transport_class("drivers.nothing:Thing")
    with pytest.raises(ConfigError, match="not a Transport"):
        transport_class("drivers.virtual:send")

    class Nameless(VirtualTransport):
        kind = ""

    with pytest.raises(ValueError, match="no kind"):
        register_transport(Nameless)
    assert issubclass(Carrier, Transport)


async def test_spoofed_senders_share_one_counter_beyond_the_cap() -> None:
    async with VirtualTransport("v-spoof") as t:
        for i in range(queued.MAX_PEERS + 50):
            t.inject(frame(0), peer=f"10.0.{i // 256}.{i % 256}:5000")
        await t.close()
        got = [a async for a in t]
    assert sum(len(a.frames) for a in got) == queued.MAX_PEERS + 50
    assert len(t.inputs) == queued.MAX_PEERS + 1
    assert t.inputs["virtual:v-spoof/other"].frames_ok == 50
