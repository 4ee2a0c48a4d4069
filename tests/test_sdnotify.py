"""sd_notify against a datagram socket bound by the test, as systemd would bind it."""

from __future__ import annotations

import logging
import os
import secrets
import socket
import threading
from collections.abc import Iterator
from pathlib import Path

import pytest

from wmps_acq.sdnotify import SdNotifier, watchdog_interval_s

#: Bound on waiting for a datagram (s): it is local, so this only trips on bugs.
RECV_TIMEOUT_S = 2.0
#: Datagrams sent at most into a receiver that never reads (its queue holds ~10).
FILL_LIMIT = 100_000


def receiver(address: str | bytes) -> socket.socket:
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(address)
    sock.settimeout(RECV_TIMEOUT_S)
    return sock


@pytest.fixture
def path_socket(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Iterator[socket.socket]:
    """A filesystem-path notify socket, exported as NOTIFY_SOCKET."""
    path = tmp_path / "notify.sock"
    sock = receiver(str(path))
    monkeypatch.setenv("NOTIFY_SOCKET", str(path))
    yield sock
    sock.close()


def test_ready_watchdog_stopping_arrive_in_order(path_socket: socket.socket) -> None:
    with SdNotifier() as notifier:
        assert notifier.enabled
        assert notifier.ready("2 inputs open")
        assert notifier.watchdog()
        assert notifier.stopping()
    assert path_socket.recv(4096) == b"READY=1\nSTATUS=2 inputs open"
    assert path_socket.recv(4096) == b"WATCHDOG=1"
    assert path_socket.recv(4096) == b"STOPPING=1"


def test_abstract_namespace_socket(monkeypatch: pytest.MonkeyPatch) -> None:
    name = f"wmps-acq-test-{secrets.token_hex(6)}"
    sock = receiver(b"\0" + name.encode())
    monkeypatch.setenv("NOTIFY_SOCKET", "@" + name)
    try:
        with SdNotifier() as notifier:
            assert notifier.ready()
        assert sock.recv(4096) == b"READY=1"
    finally:
        sock.close()


def test_status_text_is_kept_on_one_line(path_socket: socket.socket) -> None:
    with SdNotifier() as notifier:
        notifier.status("broker down\nretrying")
    assert path_socket.recv(4096) == b"STATUS=broker down retrying"


def test_without_notify_socket_everything_is_a_no_op(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("NOTIFY_SOCKET", raising=False)
    notifier = SdNotifier()
    assert not notifier.enabled
    assert not notifier.ready()
    assert not notifier.watchdog()
    assert notifier.failures == 0


def test_unreachable_socket_never_raises_and_warns_once(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    notifier = SdNotifier(str(tmp_path / "nobody-listens.sock"))
    with caplog.at_level(logging.WARNING, logger="wmps_acq.sdnotify"):
        assert not notifier.ready()
        assert not notifier.watchdog()
    notifier.close()
    assert notifier.failures == 2
    assert len(caplog.records) == 1


def test_a_full_receiver_queue_fails_the_notification_instead_of_blocking(
    path_socket: socket.socket, caplog: pytest.LogCaptureFixture
) -> None:
    """systemd reading late must not stall the service (its event loop sends the
    watchdog pings): once the receiver's queue is full a notification fails at once,
    counted and warned about once, and the next one after the queue drained is sent."""
    notifier = SdNotifier()
    sent: list[bool] = []

    def fill() -> None:  # in a thread: a blocking send is then seen, not a hung test
        while len(sent) < FILL_LIMIT and (not sent or sent[-1]):
            sent.append(notifier.watchdog())

    filler = threading.Thread(target=fill)
    with caplog.at_level(logging.WARNING, logger="wmps_acq.sdnotify"):
        filler.start()
        filler.join(RECV_TIMEOUT_S)
        blocked = filler.is_alive()
        if blocked:  # the receiver gone, the blocked send returns (refused)
            path_socket.close()
            filler.join()
        assert not blocked, f"notify blocked on a full queue after {len(sent)} datagrams"
    assert sent[-1] is False
    assert sent.count(True) == len(sent) - 1 > 0  # the queue held some
    assert notifier.failures == 1
    assert len(caplog.records) == 1
    for _ in sent[:-1]:
        assert path_socket.recv(4096) == b"WATCHDOG=1"
    assert notifier.watchdog()
    assert path_socket.recv(4096) == b"WATCHDOG=1"
    notifier.close()


def test_unsupported_address_is_ignored(caplog: pytest.LogCaptureFixture) -> None:
    with caplog.at_level(logging.WARNING, logger="wmps_acq.sdnotify"):
        notifier = SdNotifier("vsock:2:1234")
    assert not notifier.enabled
    assert "ignored" in caplog.text


@pytest.mark.parametrize(
    ("env", "expected"),
    [
        ({"WATCHDOG_USEC": "20000000"}, 10.0),
        ({"WATCHDOG_USEC": "20000000", "WATCHDOG_PID": str(os.getpid())}, 10.0),
        ({"WATCHDOG_USEC": "20000000", "WATCHDOG_PID": str(os.getpid() + 1)}, None),
        ({"WATCHDOG_USEC": "0"}, None),
        ({"WATCHDOG_USEC": "soon"}, None),
        ({}, None),
    ],
)
def test_watchdog_interval_is_half_the_timeout_for_this_process(
    env: dict[str, str], expected: float | None
) -> None:
    assert watchdog_interval_s(env) == expected
