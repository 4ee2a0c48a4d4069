"""A stand-in for systemd's notification socket: what the service tells systemd, in tests.

The service sends ``READY=1``, ``WATCHDOG=1``, ``STOPPING=1`` (sd_notify) as
datagrams to the Unix socket named by ``NOTIFY_SOCKET``; binding that socket
in the test receives them without systemd (the reliability guide's way).
"""

from __future__ import annotations

import asyncio
import contextlib
import socket
from pathlib import Path

import pytest

#: The watchdog interval the tests run the service with: a WATCHDOG=1 every 0.1 s.
WATCHDOG_USEC = "200000"


def notify_socket(tmp_path: Path) -> socket.socket:
    """A bound, non-blocking datagram socket at ``tmp_path / "notify.sock"``."""
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(str(tmp_path / "notify.sock"))
    sock.setblocking(False)
    return sock


def systemd_listening(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> socket.socket:
    """Run the service as under systemd: `notify_socket` bound and named by
    ``NOTIFY_SOCKET``, the watchdog set (`WATCHDOG_USEC`) for this process."""
    sock = notify_socket(tmp_path)
    monkeypatch.setenv("NOTIFY_SOCKET", str(tmp_path / "notify.sock"))
    monkeypatch.setenv("WATCHDOG_USEC", WATCHDOG_USEC)
    monkeypatch.delenv("WATCHDOG_PID", raising=False)
    return sock


async def notifications_until(sock: socket.socket, wanted: str, seen: list[str]) -> None:
    """Receive notifications into ``seen`` (one per line) until ``wanted`` is among them."""
    loop = asyncio.get_running_loop()
    while wanted not in seen:
        data = await loop.sock_recv(sock, 4096)
        seen.extend(data.decode().splitlines())


async def watchdog_pings_within(sock: socket.socket, seconds: float) -> int:
    """WATCHDOG=1 notifications received on ``sock`` within the next ``seconds``."""
    seen: list[str] = []
    with contextlib.suppress(TimeoutError):
        async with asyncio.timeout(seconds):
            await notifications_until(sock, "never sent", seen)
    return seen.count("WATCHDOG=1")


def pending(sock: socket.socket) -> list[str]:
    """The notifications already received on ``sock`` (without waiting)."""
    seen: list[str] = []
    with contextlib.suppress(BlockingIOError):
        while True:
            seen.extend(sock.recv(4096).decode().splitlines())
    return seen
