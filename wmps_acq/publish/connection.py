"""How one broker connection is built: an aiomqtt client with TLS and our settings.

Also home of two workarounds for measured defects of paho 2.x / aiomqtt 2.5.1
(each pinned by a test that fails without it), kept out of the publisher's
lifecycle logic.
"""

from __future__ import annotations

import asyncio
import logging
import socket
import ssl
from collections.abc import Callable
from typing import Any

import aiomqtt
import paho.mqtt.client as mqtt

from wmps_acq.config import MqttConfig

log = logging.getLogger(__name__)


#: Nagle's algorithm off on the MQTT socket. paho leaves it on, and then a small
#: publish waits whenever an earlier one is unacknowledged (the peer's delayed ACK):
#: measured here, that put 15-17 ms on the p99 of pose delivery (bench/latency.py);
#: the broker needs the same (mosquitto: ``set_tcp_nodelay true``).
NO_DELAY = ((socket.IPPROTO_TCP, socket.TCP_NODELAY, 1),)
#: Longest wait for the CONNACK, the subscription's and the status messages' acks (s), if
#: ``keepalive_s`` is longer. A broker answers in milliseconds; this bounds a broker that
#: stopped answering. A socket that closes before the CONNACK fails the attempt at once
#: instead (`_FailConnectOnEarlyClose`).
ACK_TIMEOUT_S = 5.0

class _ErrorsAsWarnings(logging.Filter):
    """paho logs a reset socket ("failed to receive on socket") at ERROR on every
    broker loss; the publisher logs the outage itself, once. paho's own lines
    stay visible, as warnings."""

    def filter(self, record: logging.LogRecord) -> bool:
        if record.levelno >= logging.ERROR:
            record.levelno, record.levelname = logging.WARNING, "WARNING"
        return True


#: paho's and aiomqtt's own messages (the client's `logger`).
paho_log = logging.getLogger("wmps_acq.publish.paho")
paho_log.addFilter(_ErrorsAsWarnings())


class _ClosingSSLSocket(ssl.SSLSocket):
    """An SSLSocket that closes itself when its handshake fails.

    paho 2.x (``Client._ssl_wrap_socket``) drops the socket of a failed
    handshake without closing it, so every refused attempt (bad certificate,
    wrong host name) would leave a file descriptor to the garbage collector.
    """

    def do_handshake(self, block: bool = False) -> None:
        try:
            super().do_handshake(block)
        except BaseException:
            self.close()
            raise


class _FdRaceGuardedLoop:
    """The running loop as aiomqtt 2.5.1 sees it, minus one race on a dying socket.

    aiomqtt registers paho's socket with ``call_soon_threadsafe(loop.add_writer,
    fd, ...)``; when the broker connection drops between that call and its
    execution, the fd is already closed and asyncio logs "Exception in callback
    ... Bad file descriptor" at ERROR level on every broker loss. An fd that is
    gone has nothing left to watch, so here that is a debug line. Everything
    else is the real loop.
    """

    def __init__(self, loop: asyncio.AbstractEventLoop) -> None:
        self._loop = loop

    def __getattr__(self, name: str) -> Any:
        return getattr(self._loop, name)

    def add_reader(self, fd: int, callback: Callable[[], object]) -> None:
        try:
            self._loop.add_reader(fd, callback)
        except (OSError, ValueError) as exc:
            log.debug("MQTT socket closed before its reader was registered: %s", exc)

    def add_writer(self, fd: int, callback: Callable[[], object]) -> None:
        try:
            self._loop.add_writer(fd, callback)
        except (OSError, ValueError) as exc:
            log.debug("MQTT socket closed before its writer was registered: %s", exc)


class _FailConnectOnEarlyClose:
    """Fails a connection attempt as soon as its socket closes before the CONNACK, with why.

    aiomqtt 2.5.1 ignores a disconnection before the CONNACK (its ``_on_disconnect``
    returns early), so an attempt the broker resets at once (plain MQTT to a TLS
    listener, a client certificate it rejects: measured, ``Connection reset by peer``
    and ``TLSV1_ALERT_DECRYPT_ERROR``) sat out the whole CONNACK wait, ``ACK_TIMEOUT_S``,
    per attempt whatever the backoff, and failed as "Operation timed out", the real
    cause left in paho's own log line only. Here paho's disconnection callback fails
    the CONNACK wait at once, with the socket error paho logged for this attempt (its
    ``on_log`` hook, set only until the CONNACK: paho formats every packet's debug line
    for it). paho calls both from the event loop's reader/writer callbacks (aiomqtt
    drives the socket there); the future is still set through ``call_soon_threadsafe``,
    which is right from any thread.
    """

    def __init__(self, client: aiomqtt.Client) -> None:
        self._client = client
        self._error: str | None = None
        paho = client._client
        self._aiomqtt_on_connect = client._on_connect  # what aiomqtt gave paho
        self._aiomqtt_on_disconnect = client._on_disconnect
        paho.on_log = self._on_log
        paho.on_connect = self._on_connect
        paho.on_disconnect = self._on_disconnect

    def _on_log(self, paho: mqtt.Client, userdata: Any, level: int, buf: str) -> None:
        if level == mqtt.MQTT_LOG_ERR:
            self._error = buf

    def _on_connect(self, paho: mqtt.Client, *args: Any) -> None:
        paho.on_log = None  # the CONNACK came: nothing more to explain
        self._aiomqtt_on_connect(paho, *args)

    def _on_disconnect(self, paho: mqtt.Client, *args: Any) -> None:
        self._aiomqtt_on_disconnect(paho, *args)
        if not self._client._connected.done():
            why = self._error or "no error on the socket: it was closed cleanly"
            self._client._loop.call_soon_threadsafe(
                self._fail, f"the broker closed the connection before its CONNACK: {why}"
            )

    def _fail(self, why: str) -> None:
        """Fail the CONNACK wait of `__aenter__`, if it is still waiting.

        While it waits it holds the client's lock and the CONNACK future is not done;
        after its own timeout it has released the lock and left a fresh future
        nobody awaits, which must stay untouched (an exception never retrieved).
        """
        connected = self._client._connected
        if self._client._lock.locked() and not connected.done():
            connected.set_exception(aiomqtt.MqttError(why))


def close_now(client: aiomqtt.Client) -> None:
    """End ``client``'s connection at once: a DISCONNECT written if the socket takes it
    now, then the socket closed, without waiting for the broker.

    For the two places aiomqtt 2.5.1 would otherwise keep it open. A connection attempt
    whose CONNACK did not come fails with its socket open: a frozen broker that resumes
    serves that CONNECT too, the next attempt takes the session over, and the broker
    publishes its last will ('offline'); with the DISCONNECT behind the CONNECT, it
    drops the will instead. And leaving the context after stop()'s budget queues the
    DISCONNECT behind whatever paho still has to send and waits ``timeout`` for it,
    which a broker that stopped reading never gives. paho's own close also unregisters
    the socket from the event loop.
    """
    paho = client._client
    try:
        if paho.disconnect() == mqtt.MQTT_ERR_SUCCESS:
            paho.loop_write()  # as much as the socket takes now (all of it: a new one)
    except (OSError, RuntimeError, ValueError) as exc:  # the socket may be gone already
        log.debug("MQTT disconnect on close: %s", exc)
    try:
        paho._sock_close()
    except (OSError, RuntimeError, ValueError) as exc:
        log.debug("MQTT socket close: %s", exc)


def tls_context(config: MqttConfig) -> ssl.SSLContext | None:
    """The TLS context the [mqtt] section asks for, or None without TLS.

    Verifies the broker certificate against `ca_file` (system CAs when absent);
    `certfile`/`keyfile` authenticate this client; `tls_insecure` skips only the
    host name check (the certificate chain is still verified), as in paho.
    """
    if not config.tls:
        return None
    context = ssl.create_default_context(cafile=config.ca_file)
    if config.certfile:
        context.load_cert_chain(config.certfile, config.keyfile)
    if config.tls_insecure:
        context.check_hostname = False
    context.sslsocket_class = _ClosingSSLSocket
    return context


def make_client(
    config: MqttConfig,
    will: aiomqtt.Will | None,
    tls: ssl.SSLContext | None,
    window: int,
    *,
    persistent: bool = True,
) -> aiomqtt.Client:
    """A new aiomqtt client for one connection attempt.

    Persistent session (clean_session False) under the config's stable client
    id, or (``persistent=False``, a one-off look at the broker) a clean session
    under a random id, never another client's; `will` is the last will, fixed at
    this connect; at most `window` QoS 1 messages in flight in paho. The CONNACK
    and status publishes wait at most ``keepalive_s`` or `ACK_TIMEOUT_S`,
    whichever is shorter; a socket closed before the CONNACK fails the attempt at
    once, with the socket's error.
    """
    client = aiomqtt.Client(
        config.host,
        config.port,
        username=config.username,
        password=config.password.get_secret_value() if config.password else None,
        identifier=config.effective_client_id if persistent else None,
        clean_session=not persistent,
        keepalive=config.keepalive_s,
        timeout=min(float(config.keepalive_s), ACK_TIMEOUT_S),
        will=will,
        max_inflight_messages=window,
        tls_context=tls,
        logger=paho_log,
        socket_options=NO_DELAY,
    )
    client.pending_calls_threshold = window + 2  # our window, not a leak
    client._loop = _FdRaceGuardedLoop(client._loop)  # type: ignore[assignment]
    _FailConnectOnEarlyClose(client)
    return client
