"""UDP input: processors send datagrams of whole WSP/1 frames to one port (spec section 2).

Several processors share the port; each sender address ("ip:port") gets its
own input counters. An optional allow-list drops (and counts) datagrams from
anyone else. A large ``SO_RCVBUF`` is requested before binding because the
kernel drops datagrams silently when it overflows; Linux clamps the request
to ``net.core.rmem_max`` (unless the process holds CAP_NET_ADMIN, then
``SO_RCVBUFFORCE`` is used), so the effective size is read back, logged and
reported in `stats`.
"""

from __future__ import annotations

import asyncio
import ipaddress
import logging
import platform
import socket
import sys
from collections.abc import Iterable
from typing import Any, ClassVar

from drivers.base import LinkState
from drivers.queued import Framing, QueuedTransport
from wmps_acq.errors import ConfigError, TransportError

log = logging.getLogger(__name__)

DEFAULT_RCVBUF = 8 << 20
#: Largest datagram read (UDP's limit); WSP/1 datagrams are far smaller.
MAX_DATAGRAM = 65535
#: Datagrams read per readiness callback before the loop gets to run other tasks.
READS_PER_WAKEUP = 256
#: Distinct foreign senders remembered for the health report (bounded against address floods).
MAX_FOREIGN_LISTED = 32


def parse_host_port(text: str, default_port: int = 5005) -> tuple[str, int]:
    """``"host:port"``, ``"[v6]:port"``, ``"host"`` or ``":port"`` to (host, port)."""
    host, sep, port_text = text.strip().rpartition(":")
    if not sep:
        host, port_text = text.strip(), str(default_port)
    if host.startswith("[") and host.endswith("]"):
        host = host[1:-1]
    try:
        port = int(port_text)
    except ValueError as exc:
        raise ConfigError(f"bad address {text!r}: port is not a number") from exc
    if not 0 <= port <= 0xFFFF:
        raise ConfigError(f"bad address {text!r}: port out of range")
    return host or "0.0.0.0", port  # noqa: S104 - listening on all interfaces is the default


#: Machines whose Linux numbers socket options as its generic header does (alpha, MIPS,
#: PA-RISC and SPARC number them otherwise).
_GENERIC_SOCKOPT_MACHINES = frozenset(
    {"x86_64", "i686", "i386", "aarch64", "armv7l", "armv6l", "riscv64", "ppc64le", "s390x"}
)
#: ``SO_RCVBUFFORCE`` in Linux's generic socket header.
_LINUX_SO_RCVBUFFORCE = 33


def _rcvbuf_force_option() -> int | None:
    """Linux's ``SO_RCVBUFFORCE``, None where there is none: Python's socket module does
    not export it (3.11), and looking it up there alone left a privileged service
    clamped like any other."""
    option: int | None = getattr(socket, "SO_RCVBUFFORCE", None)
    if (
        option is None
        and sys.platform == "linux"
        and platform.machine() in _GENERIC_SOCKOPT_MACHINES
    ):
        option = _LINUX_SO_RCVBUFFORCE
    return option


def _request_rcvbuf(sock: socket.socket, size: int) -> None:
    """Ask for a ``size``-byte receive buffer: beyond ``net.core.rmem_max`` if the process
    may (Linux ``SO_RCVBUFFORCE`` needs CAP_NET_ADMIN), else as much as the limit allows."""
    force = _rcvbuf_force_option()
    if force is not None:
        try:
            sock.setsockopt(socket.SOL_SOCKET, force, size)
            return
        except OSError:  # EPERM without the capability; ENOPROTOOPT on a kernel without it
            pass
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, size)


def _normalise_ip(text: str) -> str:
    try:
        return str(ipaddress.ip_address(text))
    except ValueError as exc:
        raise ConfigError(f"bad allowed source {text!r}: {exc}") from exc


class UdpTransport(QueuedTransport):
    """Listen on ``bind``; ``allow`` lists source IPs or "ip:port" (None: accept everyone)."""

    kind: ClassVar[str] = "udp"

    def __init__(
        self,
        bind: str = "0.0.0.0:5005",
        allow: Iterable[str] | None = None,
        rcvbuf: int = DEFAULT_RCVBUF,
        queue_limit: int = 65536,
    ) -> None:
        super().__init__(f"udp:{bind}", Framing.DATAGRAM, queue_limit)
        self.bind = parse_host_port(bind)
        self._allow_ips: set[str] | None = None
        self._allow_pairs: set[tuple[str, int]] = set()
        if allow is not None:
            self._allow_ips = set()
            for entry in allow:
                if entry.count(":") == 1 or entry.startswith("["):
                    host, port = parse_host_port(entry)
                    self._allow_pairs.add((_normalise_ip(host), port))
                else:
                    self._allow_ips.add(_normalise_ip(entry))
        self.rcvbuf_requested = rcvbuf
        self.rcvbuf_effective = 0
        self.foreign_datagrams = 0
        self.foreign_sources: dict[str, int] = {}
        self.socket_errors = 0
        self.address: tuple[str, int] | None = None
        self._sock: socket.socket | None = None

    def _readable(self) -> None:
        """Drain the socket (bounded), queueing each datagram in O(1).

        asyncio's own datagram transport reads one datagram per event-loop
        iteration (one ``select`` per datagram), which caps a loop at a few
        ten thousand datagrams/s; reading until EAGAIN here does not.
        """
        sock = self._sock
        if sock is None:
            return
        recvfrom = sock.recvfrom
        for _ in range(READS_PER_WAKEUP):
            try:
                data, addr = recvfrom(MAX_DATAGRAM)
            except (BlockingIOError, InterruptedError):
                return
            except OSError as exc:  # e.g. ICMP errors reported on the socket
                self._socket_error(exc)
                return
            self._datagram(data, addr)

    def _datagram(self, data: bytes, addr: tuple[str | Any, int]) -> None:
        host, port = str(addr[0]), int(addr[1])
        if host.startswith("::ffff:") and "." in host:  # an IPv4 peer of a dual-stack socket
            host = host[7:]
        if self._allow_ips is not None and not (
            host in self._allow_ips or (host, port) in self._allow_pairs
        ):
            self.foreign_datagrams += 1
            peer = f"{host}:{port}"
            if peer in self.foreign_sources or len(self.foreign_sources) < MAX_FOREIGN_LISTED:
                self.foreign_sources[peer] = self.foreign_sources.get(peer, 0) + 1
            return
        self._deliver(data, f"{host}:{port}")

    def _socket_error(self, exc: Exception) -> None:
        if self.socket_errors == 0:
            log.warning("%s: socket error %s (further ones only counted)", self.name, exc)
        self.socket_errors += 1

    async def _open(self) -> None:
        host, port = self.bind
        family = socket.AF_INET6 if ":" in host else socket.AF_INET
        sock = socket.socket(family, socket.SOCK_DGRAM)
        try:
            _request_rcvbuf(sock, self.rcvbuf_requested)
            sock.bind((host, port))
            sock.setblocking(False)
        except OSError as exc:
            sock.close()
            raise TransportError(f"{self.name}: cannot listen: {exc}") from exc
        self.rcvbuf_effective = sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)
        # Linux reports twice the granted size (the kernel's bookkeeping share included)
        granted = self.rcvbuf_effective // 2 if sys.platform == "linux" else self.rcvbuf_effective
        if granted < self.rcvbuf_requested:
            log.warning(
                "%s: receive buffer %d bytes granted of %d requested (raise net.core.rmem_max)",
                self.name,
                granted,
                self.rcvbuf_requested,
            )
        else:
            log.info("%s: receive buffer %d bytes", self.name, self.rcvbuf_effective)
        self._sock = sock
        asyncio.get_running_loop().add_reader(sock.fileno(), self._readable)
        self.address = sock.getsockname()[:2]
        self._restart()
        self.state = LinkState.OPEN

    async def _close(self) -> None:
        if self._sock is not None:
            asyncio.get_running_loop().remove_reader(self._sock.fileno())
            self._sock.close()
            self._sock = None
        self._end()

    def _extra_stats(self) -> dict[str, Any]:
        return {
            **super()._extra_stats(),
            "rcvbuf_requested": self.rcvbuf_requested,
            "rcvbuf_effective": self.rcvbuf_effective,
            "foreign_datagrams": self.foreign_datagrams,
            "foreign_sources": dict(self.foreign_sources),
            "socket_errors": self.socket_errors,
        }
