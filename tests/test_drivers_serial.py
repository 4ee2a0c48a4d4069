"""Serial driver over real pseudo-terminals and pyserial URLs: split reads, corruption,
the device vanishing and returning at the same path, socket:// and rfc2217://."""

from __future__ import annotations

import asyncio
import contextlib
import logging
import os
import random
import socket
import threading
import tty
from collections.abc import AsyncIterator, Iterator
from pathlib import Path

import pytest
import serial
from serial import rfc2217

from drivers.base import Arrival, LinkState
from drivers.serial import SerialTransport, backoff_delay
from wmps_acq.errors import TransportError
from wmps_acq.protocol import Message, Sweep, encode_message

TIMEOUT_S = 10.0


def frames(processor: int, start: int, count: int) -> list[bytes]:
    return [
        encode_message(Sweep(processor, 1, 2, r, 100 * r, 10, 20, 30, 3, 7), r % 65536)
        for r in range(start, start + count)
    ]


class Pty:
    """A pseudo-terminal pair; the test plays the device on the master side."""

    def __init__(self) -> None:
        self.master, slave = os.openpty()
        tty.setraw(slave)
        self.slave_name = os.ttyname(slave)
        os.close(slave)  # the transport opens it by name

    def write(self, data: bytes) -> None:
        os.write(self.master, data)

    def close(self) -> None:
        with contextlib.suppress(OSError):
            os.close(self.master)


@pytest.fixture
def device(tmp_path: Path) -> Iterator[tuple[Path, list[Pty]]]:
    """A stable device path (symlink) and the pty it currently points at."""
    link = tmp_path / "ttyWMPS0"
    ptys = [Pty()]
    link.symlink_to(ptys[0].slave_name)
    yield link, ptys
    for p in ptys:
        p.close()


async def receive(transport: SerialTransport, n_messages: int) -> list[Message]:
    out: list[Message] = []
    async with asyncio.timeout(TIMEOUT_S):
        while len(out) < n_messages:
            arrival: Arrival | None = await transport.recv()
            assert arrival is not None
            out.extend(arrival.messages)
    return out


@pytest.fixture
async def serial_on(device: tuple[Path, list[Pty]]) -> AsyncIterator[SerialTransport]:
    link, _ = device
    transport = SerialTransport(
        str(link), backoff_initial_s=0.01, backoff_max_s=0.05, liveness_s=0.05, seed=1
    )
    async with transport:
        yield transport


async def test_short_reads_with_pauses_decode(
    serial_on: SerialTransport, device: tuple[Path, list[Pty]]
) -> None:
    _, ptys = device
    first, second = frames(1, 0, 2)
    ptys[0].write(first[:17])
    async with asyncio.timeout(TIMEOUT_S):
        while serial_on.input_stats(serial_on.name).bytes_in < 17:  # until it has been read,
            with pytest.raises(TimeoutError):  # half a frame must yield no arrival
                async with asyncio.timeout(0.05):
                    await serial_on.recv()
    assert serial_on.inputs[serial_on.name].bytes_in == 17
    ptys[0].write(first[17:] + second[:3])
    ptys[0].write(second[3:])
    got = await receive(serial_on, 2)
    assert [m.revolution for m in got] == [0, 1]  # type: ignore[union-attr]


async def test_corruption_resynchronises(
    serial_on: SerialTransport, device: tuple[Path, list[Pty]]
) -> None:
    _, ptys = device
    f = frames(2, 0, 4)
    bad = bytearray(f[1])
    bad[30] ^= 0x40
    ptys[0].write(b"\x00\xa5noise" + f[0] + bytes(bad) + b"\xa5\x5a\x07" + f[2] + f[3])
    got = await receive(serial_on, 3)
    assert [m.revolution for m in got] == [0, 2, 3]  # type: ignore[union-attr]
    stats = serial_on.inputs[serial_on.name]
    assert (stats.crc_errors, stats.bad_version) == (1, 1)
    assert serial_on.accounting.processors[2].sequence.lost == 1


def _open_fds_on(target: str) -> int:
    count = 0
    for fd in os.listdir("/proc/self/fd"):
        with contextlib.suppress(OSError):
            if os.readlink(f"/proc/self/fd/{fd}") == target:
                count += 1
    return count


async def test_device_disappears_and_returns_at_the_same_path(
    serial_on: SerialTransport, device: tuple[Path, list[Pty]], caplog: pytest.LogCaptureFixture
) -> None:
    caplog.set_level(logging.INFO, logger="drivers.serial")
    link, ptys = device
    ptys[0].write(b"".join(frames(3, 0, 5)))
    assert len(await receive(serial_on, 5)) == 5
    assert _open_fds_on(ptys[0].slave_name) == 1

    ptys[0].write(frames(3, 5, 1)[0][:20])  # unplugged in the middle of a frame
    link.unlink()
    ptys[0].close()
    async with asyncio.timeout(TIMEOUT_S):
        await serial_on.wait_state(LinkState.BACKOFF, LinkState.CONNECTING)
    assert _open_fds_on(ptys[0].slave_name) == 0

    ptys.append(Pty())  # plugged in again: a new tty behind the same name
    link.symlink_to(ptys[1].slave_name)
    async with asyncio.timeout(TIMEOUT_S):
        await serial_on.wait_state(LinkState.OPEN)
    ptys[1].write(b"".join(frames(3, 6, 5)))
    got = await receive(serial_on, 5)
    assert [m.revolution for m in got] == [6, 7, 8, 9, 10]  # type: ignore[union-attr]
    assert _open_fds_on(ptys[1].slave_name) == 1
    assert serial_on.losses == 1
    assert serial_on.connects == 2
    assert serial_on.accounting.processors[3].sequence.lost == 1  # frame 5 never came whole
    losses = [r for r in caplog.records if "link lost" in r.getMessage()]
    recoveries = [r for r in caplog.records if "recovered" in r.getMessage()]
    assert (len(losses), len(recoveries)) == (1, 1)


async def test_a_device_node_that_vanishes_without_a_hangup_is_noticed(
    serial_on: SerialTransport, device: tuple[Path, list[Pty]], caplog: pytest.LogCaptureFixture
) -> None:
    """The node goes (udev removed it) while the open fd reports nothing, no error and no
    hang-up: the liveness check must see the path gone, close the old fd and reconnect."""
    caplog.set_level(logging.INFO, logger="drivers.serial")
    link, ptys = device
    ptys[0].write(b"".join(frames(4, 0, 3)))
    assert len(await receive(serial_on, 3)) == 3
    link.unlink()  # the pty stays open: its fd never signals anything
    async with asyncio.timeout(TIMEOUT_S):
        await serial_on.wait_state(LinkState.BACKOFF, LinkState.CONNECTING)
    assert _open_fds_on(ptys[0].slave_name) == 0  # the silent fd was closed, not leaked
    losses = [r.getMessage() for r in caplog.records if "link lost" in r.getMessage()]
    assert len(losses) == 1
    assert "device disappeared" in losses[0]

    ptys.append(Pty())
    link.symlink_to(ptys[1].slave_name)
    async with asyncio.timeout(TIMEOUT_S):
        await serial_on.wait_state(LinkState.OPEN)
    ptys[1].write(b"".join(frames(4, 3, 2)))
    got = await receive(serial_on, 2)
    assert [m.revolution for m in got] == [3, 4]  # type: ignore[union-attr]
    assert (serial_on.losses, serial_on.connects) == (1, 2)


async def test_missing_device_at_start_is_a_clear_error(tmp_path: Path) -> None:
    transport = SerialTransport(str(tmp_path / "nothing"))
    with pytest.raises(TransportError, match="cannot open"):
        await transport.open()
    assert transport.state is LinkState.CLOSED
    await transport.close()


def test_backoff_is_exponential_capped_and_jittered() -> None:
    rng = random.Random(4)
    delays = [backoff_delay(a, 0.1, 2.0, rng) for a in range(10)]
    for attempt, d in enumerate(delays):
        ceiling = min(2.0, 0.1 * 2**attempt)
        assert ceiling * 0.5 <= d <= ceiling
    assert len(set(delays)) == len(delays)


class _TcpDevice:
    """A one-connection TCP server playing a serial device server (socket://)."""

    def __init__(self) -> None:
        self.server = socket.create_server(("127.0.0.1", 0))
        self.port = self.server.getsockname()[1]
        self.conn: socket.socket | None = None

    def accept(self) -> socket.socket:
        self.server.settimeout(TIMEOUT_S)
        self.conn, _ = self.server.accept()
        return self.conn

    def close(self) -> None:
        if self.conn is not None:
            self.conn.close()
        self.server.close()


async def test_socket_url() -> None:
    device = _TcpDevice()
    try:
        transport = SerialTransport(f"socket://127.0.0.1:{device.port}")
        async with transport:
            conn = await asyncio.to_thread(device.accept)
            data = b"".join(frames(4, 0, 10))
            conn.sendall(data[:55])
            conn.sendall(data[55:])
            got = await receive(transport, 10)
            assert [m.revolution for m in got] == list(range(10))  # type: ignore[union-attr]
    finally:
        device.close()


@pytest.fixture
async def device_server() -> AsyncIterator[tuple[_TcpDevice, SerialTransport]]:
    """A device server (socket://) and an open transport on it that reconnects fast."""
    device = _TcpDevice()
    try:
        transport = SerialTransport(
            f"socket://127.0.0.1:{device.port}", backoff_initial_s=0.01, backoff_max_s=0.05
        )
        async with transport:
            yield device, transport
    finally:
        device.close()


async def test_socket_url_reconnects_when_the_device_server_drops(
    device_server: tuple[_TcpDevice, SerialTransport],
) -> None:
    device, transport = device_server
    conn = await asyncio.to_thread(device.accept)
    conn.sendall(b"".join(frames(5, 0, 3)))
    assert len(await receive(transport, 3)) == 3
    conn.close()  # the device server restarts
    conn = await asyncio.to_thread(device.accept)
    async with asyncio.timeout(TIMEOUT_S):
        await transport.wait_state(LinkState.OPEN)
    conn.sendall(b"".join(frames(5, 3, 3)))
    got = await receive(transport, 3)
    assert [m.revolution for m in got] == [3, 4, 5]  # type: ignore[union-attr]
    assert (transport.losses, transport.connects) == (1, 2)


async def test_frames_behind_line_noise_that_looks_like_a_header_are_not_held_back(
    device_server: tuple[_TcpDevice, SerialTransport],
) -> None:
    """Noise ``A5 5A 01 10 00 04`` claims a 1024-byte frame. The good frames behind it
    waited for those bytes (39 s on a link with only heartbeats), and a link break
    before they came discarded them, undecoded. Now they come out at once."""
    device, transport = device_server
    conn = await asyncio.to_thread(device.accept)
    conn.sendall(b"\x00\x11\xa5\x5a\x01\x10\x00\x04" + b"".join(frames(5, 0, 3)))
    got = await receive(transport, 3)  # the link stays up, nothing more is sent
    conn.close()
    assert [m.revolution for m in got] == [0, 1, 2]  # type: ignore[union-attr]
    stats = transport.stats()["inputs"][transport.name]
    assert (stats["frames_ok"], stats["crc_errors"]) == (3, 1)
    assert stats["bytes_skipped"] == 8  # the noise: 2 bytes and the false header


class _SocketWriter:
    def __init__(self, conn: socket.socket) -> None:
        self.conn = conn

    def write(self, data: bytes) -> None:
        self.conn.sendall(data)


class _Rfc2217Device:
    """A minimal RFC 2217 server (pyserial's PortManager) in front of a loop:// port.

    It answers the client's option negotiation and, once told to (``go``), sends
    ``payload`` telnet-escaped as if the serial line had received it.
    """

    def __init__(self, payload: bytes) -> None:
        self.server = socket.create_server(("127.0.0.1", 0))
        self.server.settimeout(TIMEOUT_S)
        self.port = self.server.getsockname()[1]
        self.payload = payload
        self.go = threading.Event()
        self.done = threading.Event()
        self.thread = threading.Thread(target=self._run, name="rfc2217 device")
        self.thread.start()

    def _run(self) -> None:
        with contextlib.suppress(TimeoutError):
            conn, _ = self.server.accept()
            self._serve(conn)

    def _serve(self, conn: socket.socket) -> None:
        conn.settimeout(0.02)
        backing = serial.serial_for_url("loop://", timeout=0)
        manager = rfc2217.PortManager(backing, _SocketWriter(conn))
        try:
            while not self.done.is_set():
                with contextlib.suppress(TimeoutError):
                    data = conn.recv(1024)
                    if not data:
                        return
                    for _ in manager.filter(data):  # answers option negotiation
                        pass
                if self.go.is_set() and self.payload:
                    conn.sendall(b"".join(manager.escape(self.payload)))
                    self.payload = b""
        finally:
            conn.close()
            backing.close()

    def close(self) -> None:
        self.done.set()
        self.thread.join(TIMEOUT_S)
        self.server.close()


# pyserial 3.5's rfc2217 client calls Thread.setDaemon/setName (harmless outside -W error)
@pytest.mark.filterwarnings("ignore:set(Daemon|Name)\\(\\) is deprecated:DeprecationWarning")
async def test_rfc2217_url() -> None:
    payload = b"".join(
        encode_message(Sweep(6, 255, 255, r, 0xFFFF_FFFF, 0xFF, 20, 30, 3, 255), r)
        for r in range(8)
    )
    assert payload.count(b"\xff") > 8  # telnet IAC bytes in the data must survive escaping
    device = _Rfc2217Device(payload)
    try:
        transport = SerialTransport(f"rfc2217://127.0.0.1:{device.port}")
        async with transport:
            device.go.set()
            got = await receive(transport, 8)
            assert [m.revolution for m in got] == list(range(8))  # type: ignore[union-attr]
    finally:
        device.close()


async def test_close_while_reconnecting_leaves_no_fd(
    serial_on: SerialTransport, device: tuple[Path, list[Pty]]
) -> None:
    link, ptys = device
    link.unlink()
    ptys[0].close()
    async with asyncio.timeout(TIMEOUT_S):
        await serial_on.wait_state(LinkState.BACKOFF)
    await serial_on.close()
    assert serial_on.state is LinkState.CLOSED
    assert _open_fds_on(ptys[0].slave_name) == 0
    async with asyncio.timeout(TIMEOUT_S):
        assert await serial_on.recv() is None
    assert serial_on.stats()["losses"] == 1


async def test_a_crashed_supervisor_ends_the_input_instead_of_hanging(
    device: tuple[Path, list[Pty]], monkeypatch: pytest.MonkeyPatch
) -> None:
    link, _ = device

    async def broken(self: SerialTransport) -> str:
        raise RuntimeError("bug")

    monkeypatch.setattr(SerialTransport, "_wait_lost", broken)
    transport = SerialTransport(str(link))
    async with transport:
        async with asyncio.timeout(TIMEOUT_S):
            assert await transport.recv() is None
        assert transport.state is LinkState.CLOSED
