"""`WmpsClient`: a typed, reconnecting subscriber to one wmps-acq service.

What it adds to a plain MQTT client, and why:

- **Typed, validated payloads**: every message is checked against the same
  pydantic models the service builds (`wmps_acq.payloads`), so a consumer
  gets a `PosePayload` whose rotation is a rotation, or nothing; a message
  that fails validation is counted and logged, never delivered, never raised.
- **Duplicates dropped, gaps reported** by ``(run_id, seq)``
  (`wmps_acq.client.sequence`): the service publishes at least once, so
  repeats after an outage are normal and must not reach a consumer that
  integrates or logs poses; lost poses must be visible, not silent.
- **Reconnection with capped, jittered backoff**: aiomqtt does not reconnect
  by itself (guides/reliability.md). With ``persistent=True`` and a fixed
  ``client_id`` the broker keeps QoS 1 poses for this subscriber while it is
  away and delivers them when it is back.
- **MQTT 5 shared subscriptions** (``share_group``) so that several consumer
  processes can split the pose stream of one service between them.

The connection runs in a background task that only queues raw messages (with
their arrival time); parsing and sequence checks happen when the consumer
takes them. A consumer slower than the stream therefore fills a bounded
queue, whose oldest messages are dropped (counted) and show up as gaps, the
same as any other loss; statuses are spared (no gap would reveal a lost one).

Limitation: paho acknowledges a QoS 1 message when it arrives, not when the
consumer has used it; messages still in this process's queue when it dies
are lost to it (the broker considers them delivered).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import ssl
import time
from collections import deque
from collections.abc import AsyncIterator, Callable, Collection, Sequence
from dataclasses import dataclass
from types import TracebackType
from typing import Generic, Literal, Self, TypeVar

import aiomqtt
from paho.mqtt.packettypes import PacketTypes
from paho.mqtt.properties import Properties
from paho.mqtt.subscribeoptions import SubscribeOptions
from pydantic import TypeAdapter, ValidationError

from wmps_acq.client.decoder import ClientStats, Event, MessageDecoder
from wmps_acq.client.sequence import Gap, StreamKind
from wmps_acq.client.topics import Kind, TopicParser
from wmps_acq.config.fields import TopicPrefix
from wmps_acq.errors import exception_leaves
from wmps_acq.payloads import (
    NAME_PATTERN,
    HealthPayload,
    Name,
    PointPayload,
    PosePayload,
    StatusPayload,
)
from wmps_acq.publish.backoff import Backoff, Outage, after_loss, restored_after
from wmps_acq.publish.connection import ACK_TIMEOUT_S, NO_DELAY
from wmps_acq.publish.link import LinkStatus

log = logging.getLogger(__name__)

#: Every kind of topic a service publishes.
ALL_KINDS: tuple[Kind, ...] = ("pose", "point", "status", "health")

#: The service's rules for a topic prefix (levels, no wildcards), shared with the config.
_PREFIX: TypeAdapter[str] = TypeAdapter(TopicPrefix)

#: An object name as the configuration allows it (and so as a pose topic carries it).
_NAME: TypeAdapter[str] = TypeAdapter(Name)

#: Session lifetime on the broker after a disconnect, for persistent sessions (s).
DEFAULT_SESSION_EXPIRY_S = 24 * 3600


@dataclass(frozen=True, slots=True)
class Delivery:
    """One event with the topic and the local arrival time of the message behind it.

    ``arrived`` is `time.monotonic()` when the client's connection task read the
    message (the pose's own ``t`` is on the signal processor's clock, which this
    host does not share); a `Gap` or `NewRun` carries the time of the message that
    revealed it. A consumer that blocks the event loop delays that reading too:
    after a 2 s ``time.sleep`` the ~60 poses that came meanwhile (1.9 s of ``t``)
    all read within 54 ms of its waking, so ``arrived`` understates their age;
    block in a thread (``asyncio.to_thread``), not in the loop.
    """

    event: Event
    topic: str
    arrived: float


class WmpsClient:
    """Subscriber to the topics of one service (one ``topic_prefix``).

    Usage::

        async with WmpsClient("broker.local", topic_prefix="cell1") as client:
            async for pose in client.poses(object="target"):
                print(pose.seq, pose.position_mm)

    ``persistent=True`` (needs ``client_id``) keeps the broker session, with its
    subscriptions and queued QoS 1 messages, for ``session_expiry_s`` after a
    disconnect. ``kinds`` selects the topics subscribed to, ``objects`` limits
    poses to the named objects (default: every object). ``share_group`` turns
    pose and point subscriptions into MQTT 5 shared subscriptions
    (``$share/{group}/...``); status and health stay ordinary subscriptions:
    every member wants the service state, and brokers differ on whether a
    shared subscription gets the retained status at all. ``track_gaps``
    defaults to True without a share group and False with one (each member
    sees only a share of every stream).
    ``on_gap`` is called for each gap as the consumer reaches it.

    The iterators (`deliveries`, `events`, `poses`, `points`, `statuses`,
    `healths`, and `next_delivery`) all consume one queue: run one at a time
    (two at once would split the messages between them); use `events` to get
    several kinds.
    """

    def __init__(
        self,
        host: str,
        port: int = 1883,
        *,
        topic_prefix: str = "wmps",
        client_id: str | None = None,
        persistent: bool = False,
        session_expiry_s: int = DEFAULT_SESSION_EXPIRY_S,
        qos: Literal[0, 1] = 1,
        username: str | None = None,
        password: str | None = None,
        tls: ssl.SSLContext | None = None,
        kinds: Collection[Kind] = ALL_KINDS,
        objects: Sequence[str] | None = None,
        share_group: str | None = None,
        track_gaps: bool | None = None,
        on_gap: Callable[[Gap], None] | None = None,
        keepalive_s: int = 30,
        reconnect_min_s: float = 0.1,
        reconnect_max_s: float = 10.0,
        queue_size: int = 10000,
    ) -> None:
        if persistent and not client_id:
            msg = "a persistent session needs a fixed client_id (the broker keys sessions by it)"
            raise ValueError(msg)
        try:
            _PREFIX.validate_python(topic_prefix)
        except ValidationError as exc:
            msg = f"topic_prefix {exc.errors()[0]['msg']}"
            raise ValueError(msg) from None
        if share_group is not None and not share_group.isidentifier():
            msg = f"share_group must be a plain name (letters, digits, _), got {share_group!r}"
            raise ValueError(msg)
        unknown = set(kinds) - set(ALL_KINDS)
        if unknown or not kinds:
            msg = f"kinds must be a non-empty subset of {ALL_KINDS}, got {sorted(kinds)}"
            raise ValueError(msg)
        if queue_size < 1:
            msg = f"queue_size must be >= 1, got {queue_size}"
            raise ValueError(msg)
        # Out of the protocol's ranges, paho would refuse each connection attempt (a
        # traceback per retry, for ever) or, for the port, silently wrap it modulo 2**16.
        _check_range("port", port, 1, 65535)
        _check_range("keepalive_s", keepalive_s, 0, 65535)
        _check_range("session_expiry_s", session_expiry_s, 0, 2**32 - 1)
        _check_objects(objects, kinds)
        self.host = host
        self.port = port
        self.parser = TopicParser(topic_prefix)
        self.client_id = client_id
        self.persistent = persistent
        self.session_expiry_s = session_expiry_s
        self.qos = qos
        self._auth = (username, password)
        self._tls = tls
        self.kinds = tuple(k for k in ALL_KINDS if k in kinds)
        self.objects = tuple(objects) if objects is not None else None
        self.share_group = share_group
        self.stats = ClientStats()
        self.decoder = MessageDecoder(
            self.parser,
            self.stats,
            track_gaps=share_group is None if track_gaps is None else track_gaps,
            on_gap=on_gap,
        )
        self.keepalive_s = keepalive_s
        self._backoff = Backoff(reconnect_min_s, reconnect_max_s)
        self._queue: deque[tuple[str, bytes, float]] = deque()
        self._queue_size = queue_size
        self._wakeup = asyncio.Event()
        self._link = LinkStatus()
        self._task: asyncio.Task[None] | None = None
        self._pending: deque[Delivery] = deque()

    # ----------------------------------------------------------------- lifecycle

    async def __aenter__(self) -> Self:
        """Start the connection task; returns at once (see `wait_connected`)."""
        self._task = asyncio.get_running_loop().create_task(self._run(), name="wmps-client")
        return self

    async def __aexit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task
            self._task = None
        self._set_connected(False)

    @property
    def connected(self) -> bool:
        """True while a broker connection with acknowledged subscriptions is up."""
        return self._link.up

    async def wait_connected(self) -> None:
        """Return once subscribed (wrap in `asyncio.timeout`; no deadline here)."""
        await self._link.wait_up()

    async def wait_disconnected(self) -> None:
        """Return once no connection is up (for supervision and tests; no deadline here)."""
        await self._link.wait_down()

    def _set_connected(self, up: bool) -> None:
        self._link.set(up)

    def resume(self, kind: StreamKind, name: str, run_id: str, last_seq: int) -> None:
        """Continue the duplicate and gap checks of a stream from an earlier process.

        A consumer that stores the (run_id, seq) of the last pose (or point) it used
        passes it here before iterating: poses its predecessor received but never
        used (still queued in it when it died) are then reported as a gap, as those
        lost to the broker are (`SequenceTracker.resume`).
        """
        self.decoder.tracker.resume(kind, name, run_id, last_seq)

    def subscriptions(self) -> list[str]:
        """The topic filters this client subscribes to."""
        shared = f"$share/{self.share_group}/" if self.share_group else ""
        filters: list[str] = []
        if "pose" in self.kinds:
            names = self.objects if self.objects is not None else ("+",)
            filters += [shared + self.parser.topics.pose(n) for n in names]
        if "point" in self.kinds:
            filters.append(shared + self.parser.topics.all_points)
        if "status" in self.kinds:
            filters.append(self.parser.topics.status)
        if "health" in self.kinds:
            filters.append(self.parser.topics.health)
        return filters

    # ----------------------------------------------------------------- consuming

    async def next_delivery(self) -> Delivery:
        """The next event with its topic and arrival time, duplicates removed.

        Decoded events wait in the client, not in an iterator, so leaving a loop
        early (``break``) loses nothing: the next call goes on from there.
        """
        if self._task is None:
            msg = "iterate inside `async with WmpsClient(...)`: that starts the connection"
            raise RuntimeError(msg)
        while not self._pending:
            while not self._queue:
                self._wakeup.clear()
                await self._wakeup.wait()
            topic, payload, arrived = self._queue.popleft()
            events = self.decoder.decode(topic, payload)
            self._pending.extend(Delivery(e, topic, arrived) for e in events)
        return self._pending.popleft()

    def deliveries(self) -> AsyncIterator[Delivery]:
        """Every event with its topic and local arrival time."""
        return _Feed(self, lambda d: d)

    def events(self) -> AsyncIterator[Event]:
        """Every payload and `Gap`/`NewRun` event, in arrival order."""
        return _Feed(self, lambda d: d.event)

    def poses(self, object: str | None = None) -> AsyncIterator[PosePayload]:
        """Poses (of `object` only, if given); other events are consumed and dropped."""
        return _Feed(self, lambda d: _pick(d.event, PosePayload, "object", object))

    def points(self, name: str | None = None) -> AsyncIterator[PointPayload]:
        """Point positions (of `name` only, if given); other events are dropped."""
        return _Feed(self, lambda d: _pick(d.event, PointPayload, "name", name))

    def statuses(self) -> AsyncIterator[StatusPayload]:
        """Service status changes (the retained one first); other events are dropped."""
        return _Feed(self, lambda d: _pick(d.event, StatusPayload))

    def healths(self) -> AsyncIterator[HealthPayload]:
        """Health reports; other events are dropped."""
        return _Feed(self, lambda d: _pick(d.event, HealthPayload))

    # ----------------------------------------------------------------- connection

    def _client(self) -> aiomqtt.Client:
        connect = Properties(PacketTypes.CONNECT)  # type: ignore[no-untyped-call]  # paho
        connect.SessionExpiryInterval = self.session_expiry_s if self.persistent else 0
        username, password = self._auth
        return aiomqtt.Client(
            self.host,
            self.port,
            identifier=self.client_id,
            protocol=aiomqtt.ProtocolVersion.V5,
            clean_start=not self.persistent,
            properties=connect,
            username=username,
            password=password,
            tls_context=self._tls,
            keepalive=self.keepalive_s,
            # The publisher's bound; keepalive 0 means no keepalive, not a zero timeout.
            timeout=min(float(self.keepalive_s or ACK_TIMEOUT_S), ACK_TIMEOUT_S),
            logger=log,
            socket_options=NO_DELAY,  # its acknowledgements are not held back either
        )

    async def _subscribe(self, client: aiomqtt.Client) -> None:
        filters = self.subscriptions()
        codes = await client.subscribe([(f, SubscribeOptions(qos=self.qos)) for f in filters])
        refused = [f for f, code in zip(filters, codes, strict=True) if _refused(code)]
        if refused:
            msg = f"broker refused subscription(s) {refused}: {list(codes)}"
            raise aiomqtt.MqttError(msg)

    async def _run(self) -> None:
        """Connect, subscribe, queue messages; on loss wait a backoff and start over."""
        outage: Outage | None = None
        while True:
            up_since: float | None = None
            try:
                async with self._client() as client, asyncio.TaskGroup() as tg:
                    # Receiving from the start: a connection lost while the SUBACK is
                    # awaited ends the attempt at once (aiomqtt fails no pending call
                    # then; the subscribe would sit out keepalive_s), and what a
                    # persistent session queued is taken as soon as it arrives.
                    tg.create_task(self._receive(client))
                    await self._subscribe(client)
                    up_since = time.monotonic()
                    self._restored(outage, up_since)
            except* Exception as group:
                outage = self._lost(outage, up_since, group)
            await asyncio.sleep(self._backoff.next_delay())  # backoff, not synchronisation

    async def _receive(self, client: aiomqtt.Client) -> None:
        """Queue every message until the connection is lost (then MqttError)."""
        async for message in client.messages:
            self._enqueue(message)

    def _restored(self, outage: Outage | None, up_since: float) -> None:
        """The subscriptions are acknowledged: count it, say so once per outage."""
        self.stats.connections += 1
        self._set_connected(True)
        if (lasted := restored_after(outage, up_since)) is not None:
            log.info("MQTT subscription restored after %.1f s", lasted)

    def _lost(
        self, outage: Outage | None, up_since: float | None, group: BaseExceptionGroup[Exception]
    ) -> Outage:
        """Count and log a lost or refused connection; returns the outage it belongs to
        (`publish.backoff.after_loss`: the publisher's rule)."""
        self._set_connected(False)
        self.stats.connection_errors += 1
        _, unexpected = group.split(aiomqtt.MqttError)
        if unexpected is not None:
            # Anything but MqttError is a bug that must not end the subscription either.
            log.error("MQTT subscriber failed unexpectedly", exc_info=unexpected)
        now = time.monotonic()
        outage, news = after_loss(outage, up_since, now, self._backoff)
        reasons = "; ".join(str(e) for e in exception_leaves(group))
        if news == "lost":
            log.warning(
                "MQTT connection to %s:%d lost or refused (%s); retrying",
                self.host,
                self.port,
                reasons,
            )
        elif news == "dropped" and up_since is not None:
            log.warning(
                "MQTT connection to %s:%d dropped %.1f s after it was made (%s): another "
                "consumer with client_id %r, or a broker limit? Retrying with backoff up to "
                "%.1f s; further drops are counted (stats.connection_errors)",
                self.host,
                self.port,
                now - up_since,
                reasons,
                self.client_id,
                self._backoff.max_s,
            )
        return outage

    def _enqueue(self, message: aiomqtt.Message) -> None:
        self.stats.received += 1
        if len(self._queue) >= self._queue_size:
            self.stats.overflow += 1
            self._drop_oldest()
        self._queue.append((message.topic.value, message.payload, time.monotonic()))
        self._wakeup.set()

    def _drop_oldest(self) -> None:
        """Make room in a full queue: drop its oldest message that is not a status.

        A lost pose or point shows up as a gap (its stream's seq), a lost health
        report is followed by the next within 5 s; but nothing would ever reveal a
        lost status: the retained message is not sent again, so a consumer that fell
        behind when the service went offline would take it for online until the
        service next changed state. Only a queue holding nothing but statuses (they
        are rare, one per connect or exit) gives up its oldest.
        """
        status = self.parser.topics.status
        index = next((i for i, (topic, _, _) in enumerate(self._queue) if topic != status), 0)
        del self._queue[index]


T = TypeVar("T")


class _Feed(Generic[T]):
    """An async iterator over a client's deliveries, mapped and filtered by `pick`.

    A plain iterator object rather than an async generator: abandoning it
    (``break``) leaves nothing to finalise, no pending ``aclose`` task.
    """

    def __init__(self, client: WmpsClient, pick: Callable[[Delivery], T | None]) -> None:
        self._client = client
        self._pick = pick

    def __aiter__(self) -> Self:
        return self

    async def __anext__(self) -> T:
        while (item := self._pick(await self._client.next_delivery())) is None:
            pass
        return item


def _pick(event: Event, kind: type[T], field: str = "", name: str | None = None) -> T | None:
    """`event` if it is a `kind` (named `name`, when given), else None."""
    if isinstance(event, kind) and (name is None or getattr(event, field) == name):
        return event
    return None


def _check_range(name: str, value: int, low: int, high: int) -> None:
    """Refuse a `value` that is not an integer in low..high (ValueError naming it)."""
    if isinstance(value, bool) or not isinstance(value, int) or not low <= value <= high:
        msg = f"{name} must be an integer in {low}..{high}, got {value!r}"
        raise ValueError(msg)


def _check_objects(objects: Sequence[str] | None, kinds: Collection[Kind]) -> None:
    """Refuse object names that no service publishes, before they reach a topic filter.

    A name with ``+``, ``#`` or ``/`` makes a filter that paho rejects, or one that
    matches another topic than the object's: either way the client would retry
    for ever and never receive a pose. A plain string would be taken letter by
    letter, as the objects "t", "a", "r", ...
    """
    if objects is None:
        return
    if isinstance(objects, str):
        msg = f"objects must be a list of object names, got the string {objects!r}"
        raise ValueError(msg)
    bad = [n for n in objects if not _is_name(n)]
    if bad:
        msg = f"objects must be object names ({NAME_PATTERN}, at most 128), got {bad!r}"
        raise ValueError(msg)
    if not objects and set(kinds) <= {"pose"}:
        msg = "objects=[] with kinds=['pose'] subscribes to nothing"
        raise ValueError(msg)


def _is_name(value: str) -> bool:
    try:
        _NAME.validate_python(value)
    except ValidationError:
        return False
    return True


def _refused(code: object) -> bool:
    """True for a SUBACK code that refuses a subscription (MQTT 5: >= 0x80)."""
    value = getattr(code, "value", code)
    return isinstance(value, int) and value >= 0x80
