"""UDP driver over loopback: several processors, multi-frame datagrams, loss, duplication,
corruption, a foreign sender, and the receive buffer."""

from __future__ import annotations

import asyncio
import json
import platform
import socket
import sys
from collections.abc import AsyncIterator, Iterator
from pathlib import Path

import pytest

from drivers.base import Arrival, LinkState, create_transport
from drivers.udp import UdpTransport, parse_host_port
from wmps_acq.errors import ConfigError, TransportError
from wmps_acq.protocol import Hello, Message, Sweep, encode_message

RECV_TIMEOUT_S = 5.0


def sweep(processor: int, revolution: int) -> Sweep:
    return Sweep(processor, 1, 2, revolution, 1000 * revolution, 10, 20, 30, 3, 99)


@pytest.fixture
def sender() -> Iterator[socket.socket]:
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    yield sock
    sock.close()


@pytest.fixture
async def udp() -> AsyncIterator[UdpTransport]:
    transport = UdpTransport(bind="127.0.0.1:0", rcvbuf=1 << 20)
    async with transport:
        yield transport


async def collect(transport: UdpTransport, n_messages: int) -> list[Arrival]:
    arrivals: list[Arrival] = []
    async with asyncio.timeout(RECV_TIMEOUT_S):
        while sum(len(a.messages) for a in arrivals) < n_messages:
            arrival = await transport.recv()
            assert arrival is not None
            arrivals.append(arrival)
    return arrivals


def messages_of(arrivals: list[Arrival]) -> list[Message]:
    return [m for a in arrivals for m in a.messages]


async def test_two_processors_multi_frame_datagrams(udp: UdpTransport) -> None:
    assert udp.address is not None
    socks = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(2)]
    try:
        sent: dict[int, list[Message]] = {1: [], 2: []}
        for pid, sock in zip((1, 2), socks, strict=True):
            sock.bind(("127.0.0.1", 0))
            msgs: list[Message] = [Hello(pid, 0x0100, 100_000_000, 8)]
            msgs += [sweep(pid, r) for r in range(30)]
            frames = [encode_message(m, seq) for seq, m in enumerate(msgs)]
            for i in range(0, len(frames), 3):  # three frames per datagram
                sock.sendto(b"".join(frames[i : i + 3]), udp.address)
            sent[pid] = msgs
        arrivals = await collect(udp, 62)
    finally:
        for sock in socks:
            sock.close()
    for pid in (1, 2):
        got = [m for a in arrivals for m in a.messages if m.processor_id == pid]
        assert got == sent[pid]
        stats = udp.accounting.processors[pid]
        assert stats.sequence.lost == 0
        assert stats.frames[0x10] == 30
    assert {a.source for a in arrivals} == {udp.name}
    assert len({a.peer for a in arrivals}) == 2
    assert sum(len(a.frames) for a in arrivals) == 62
    health = json.loads(json.dumps(udp.stats()))  # JSON-ready as it stands
    assert health["processors"]["1"]["frames"] == {"hello": 1, "sweep": 30}
    peers = [k for k in udp.inputs if k.startswith(udp.name + "/127.0.0.1:")]
    assert len(peers) == 2
    assert all(udp.inputs[k].frames_ok == 31 for k in peers)


async def test_loss_duplication_and_reordering_are_counted(
    udp: UdpTransport, sender: socket.socket
) -> None:
    assert udp.address is not None
    frames = [encode_message(sweep(5, r), r) for r in range(10)]
    order = [0, 1, 2, 2, 4, 3, 6, 7, 9]  # 2 duplicated, 3 late, 5 and 8 lost
    for i in order:
        sender.sendto(frames[i], udp.address)
    arrivals = await collect(udp, len(order))
    assert [m.revolution for m in messages_of(arrivals)] == order  # type: ignore[union-attr]
    seq = udp.accounting.processors[5].sequence
    assert (seq.lost, seq.duplicates, seq.late) == (2, 1, 1)


async def test_bad_frame_discards_only_the_rest_of_its_datagram(
    udp: UdpTransport, sender: socket.socket
) -> None:
    assert udp.address is not None
    f = [encode_message(sweep(3, r), r) for r in range(5)]
    corrupt = bytearray(f[1])
    corrupt[20] ^= 0xFF
    sender.sendto(f[0] + bytes(corrupt) + f[2], udp.address)  # f[2] is lost with it
    sender.sendto(b"junk" + f[3], udp.address)  # no frame where one should start
    sender.sendto(f[4] + f[4][:7], udp.address)  # ends inside a frame
    arrivals = await collect(udp, 2)
    assert [m.revolution for m in messages_of(arrivals)] == [0, 4]  # type: ignore[union-attr]
    (key,) = udp.inputs
    stats = udp.inputs[key]
    assert (stats.crc_errors, stats.no_sync, stats.truncated) == (1, 1, 1)
    assert stats.bytes_skipped == 40 + 40 + 4 + 40 + 7
    assert stats.datagrams == 3


async def test_foreign_source_is_dropped_and_counted(sender: socket.socket) -> None:
    allowed = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    allowed.bind(("127.0.0.1", 0))
    allowed_port = allowed.getsockname()[1]
    try:
        udp = UdpTransport(bind="127.0.0.1:0", allow=[f"127.0.0.1:{allowed_port}"])
        async with udp:
            assert udp.address is not None
            sender.sendto(encode_message(sweep(9, 0), 0), udp.address)
            allowed.sendto(encode_message(sweep(1, 0), 0), udp.address)
            arrivals = await collect(udp, 1)
            assert [m.processor_id for m in messages_of(arrivals)] == [1]
            # the foreign datagram was sent first, so it has been handled by now
            assert udp.foreign_datagrams == 1
            assert list(udp.foreign_sources) == [f"127.0.0.1:{sender.getsockname()[1]}"]
            assert udp.stats()["foreign_datagrams"] == 1
    finally:
        allowed.close()


@pytest.mark.skipif(not socket.has_dualstack_ipv6(), reason="needs a dual-stack IPv6 socket")
async def test_an_ipv4_source_on_a_dual_stack_bind_matches_its_ipv4_entry(
    sender: socket.socket,
) -> None:
    """On ``[::]`` an IPv4 peer shows as ``::ffff:a.b.c.d``: it is the allowed a.b.c.d."""
    udp = UdpTransport(bind="[::]:0", allow=["127.0.0.1"])
    async with udp:
        assert udp.address is not None
        sender.sendto(encode_message(sweep(1, 0), 0), ("127.0.0.1", udp.address[1]))
        arrivals = await collect(udp, 1)
    assert [m.processor_id for m in messages_of(arrivals)] == [1]
    assert arrivals[0].peer == f"127.0.0.1:{sender.getsockname()[1]}"
    assert udp.foreign_datagrams == 0


def _rmem_max() -> int:
    return int(Path("/proc/sys/net/core/rmem_max").read_text())


def _may_force_rcvbuf() -> bool:
    """The process holds CAP_NET_ADMIN (bit 12 of its effective capabilities)."""
    status = Path("/proc/self/status").read_text()
    effective = next(line for line in status.splitlines() if line.startswith("CapEff:"))
    return bool(int(effective.split()[1], 16) >> 12 & 1)


@pytest.mark.skipif(sys.platform != "linux", reason="Linux socket buffer accounting")
async def test_receive_buffer_beyond_the_limit_is_forced_or_clamped_and_logged(
    caplog: pytest.LogCaptureFixture,
) -> None:
    request = 2 * _rmem_max()
    udp = UdpTransport(bind="127.0.0.1:0", rcvbuf=request)
    async with udp:
        pass
    if _may_force_rcvbuf() and platform.machine() in ("x86_64", "aarch64"):
        # granted in full (SO_RCVBUFFORCE, which Linux has on these), reported doubled
        assert udp.rcvbuf_effective == 2 * request
        assert "raise net.core.rmem_max" not in caplog.text
    else:
        assert udp.rcvbuf_effective == 2 * _rmem_max()
        assert "raise net.core.rmem_max" in caplog.text


@pytest.mark.skipif(sys.platform != "linux", reason="Linux socket buffer accounting")
async def test_receive_buffer_is_requested_and_reported() -> None:
    udp = UdpTransport(bind="127.0.0.1:0", rcvbuf=4 << 20)
    async with udp:
        stats = udp.stats()
        assert stats["rcvbuf_requested"] == 4 << 20
        # Linux grants min(request, net.core.rmem_max), or the request with CAP_NET_ADMIN,
        # and reports twice what it granted
        assert stats["rcvbuf_effective"] in {2 * min(4 << 20, _rmem_max()), 2 * (4 << 20)}
        assert stats["state"] == "open"
    assert udp.state is LinkState.CLOSED


async def test_close_wakes_a_waiting_receiver_and_is_idempotent(udp: UdpTransport) -> None:
    waiter = asyncio.create_task(udp.recv())
    await udp.close()
    async with asyncio.timeout(RECV_TIMEOUT_S):
        assert await waiter is None
    await udp.close()


async def test_bind_failure_is_a_transport_error(udp: UdpTransport) -> None:
    assert udp.address is not None
    other = UdpTransport(bind=f"127.0.0.1:{udp.address[1]}")
    with pytest.raises(TransportError, match="cannot listen"):
        await other.open()


def test_registry_builds_udp_and_rejects_bad_options() -> None:
    transport = create_transport("udp", bind="127.0.0.1:6000")
    assert isinstance(transport, UdpTransport)
    with pytest.raises(ConfigError, match="unknown input kind"):
        create_transport("carrier-pigeon")
    with pytest.raises(ConfigError, match="udp"):
        create_transport("udp", bogus=1)
    with pytest.raises(ConfigError, match="allowed source"):
        UdpTransport(allow=["not-an-ip"])


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("0.0.0.0:5005", ("0.0.0.0", 5005)),
        (":7000", ("0.0.0.0", 7000)),
        ("[::1]:5005", ("::1", 5005)),
        ("10.0.0.1", ("10.0.0.1", 5005)),
    ],
)
def test_parse_host_port(text: str, expected: tuple[str, int]) -> None:
    assert parse_host_port(text) == expected


@pytest.mark.parametrize("text", ["host:port", "host:70000"])
def test_parse_host_port_rejects(text: str) -> None:
    with pytest.raises(ConfigError):
        parse_host_port(text)
