"""The MQTT publisher: one task owns the broker connection and drains the outbox.

Lifecycle of one connection attempt:

1. a *new* `aiomqtt.Client` with a stable client id, a persistent session
   (clean_session False) and the last will "offline / connection_lost"
   (retained, QoS 1), fixed at this connect as the contract requires;
2. once connected: the retained "online" status and a subscription to it
   (a stale last will arriving later is answered with "online" again; the
   "online" itself must come back, or the broker drops what we publish: below),
   then the outbox in order, up to `window` messages in flight at once;
3. on loss (a watcher iterating `client.messages` raises as soon as paho sees
   the socket close or a keepalive time out): every in-flight message goes back
   to the front of the outbox, the loss is logged once, and the loop waits a
   capped, jittered backoff before the next attempt; the recovery is logged
   once. The next connection sends those messages one at a time, so that one
   the broker closes the connection over (too large for it) is found and given
   up instead of taking every later connection down (outbox.py).

Why a new Client per attempt (and not paho's requeue on the same one): with a
new client, paho's internal queue dies with the connection, so the outbox is
the only place a message can be resent from, and each message is handed to
paho at most once per connection attempt. Keeping one client would make paho
resend its in-flight messages on reconnect *and* leave us unable to know which
of ours paho still holds, i.e. duplicates or, worse, a message nobody resends.
A message leaves the outbox only when `publish()` returned: for QoS 1 that is
the broker's PUBACK, so every queued pose is delivered at least once across
outages (subscribers drop duplicates by run_id/seq); for QoS 0 it is paho's
write to the socket.

The persistent session with a stable id matters to the broker, not to us: it
keeps what belongs to this client across our reconnects, and a restarted
service takes its own session over instead of leaving a stale one behind. Two
services must therefore never share a client id (the config derives it from
the topic prefix).

A broker whose ACL refuses our topics acknowledges every QoS 1 publish all the
same (MQTT 3.1.1 has no negative PUBACK; mosquitto drops the message and logs
"Denied PUBLISH"), so `published` alone cannot tell delivered from discarded.
What can is our own status: subscribed to it, we must receive the retained
"online" of this run. If it has not come within the client's ack timeout after
the subscription's SUBACK (the broker sends retained messages right behind it),
one warning names the topic and the two causes an ACL can have (it refuses our
publishes: everything is lost; or only our reading them: deliveries are fine),
and ``mqtt.own_status_echoed`` is false in health until the echo comes. MQTT 5
would name the refusal in the PUBACK (0x87, measured with mosquitto 2.0.11),
but aiomqtt 2.x's publish() returns nothing of it, and an MQTT 5 session ends
at disconnect unless given an expiry, which the persistent session relies on.

Nothing here blocks the event loop: `publish_*` only enqueue; the TCP/TLS
connect runs in aiomqtt's executor thread.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import os
import socket
import time
from datetime import UTC, datetime
from importlib.metadata import PackageNotFoundError, version
from typing import Literal

import aiomqtt
from pydantic import ValidationError

from wmps_acq.config import MqttConfig
from wmps_acq.errors import exception_leaves
from wmps_acq.payloads import (
    HealthPayload,
    PointPayload,
    PosePayload,
    PublisherStats,
    StatusPayload,
)
from wmps_acq.publish.backoff import Backoff, Outage, after_loss, restored_after
from wmps_acq.publish.connection import close_now, make_client, tls_context
from wmps_acq.publish.link import LinkStatus
from wmps_acq.publish.outbox import MAX_STRIKES, Outbox, OutboxEntry, OutgoingMessage
from wmps_acq.publish.topics import Topics

log = logging.getLogger(__name__)

#: Messages handed to paho and not yet acknowledged, at most. Pipelining keeps
#: the latency of a pose near one broker round trip under load; the bound keeps
#: paho's own queues (which die with the connection) short.
DEFAULT_WINDOW = 32

#: QoS of the retained status messages: the last will and online/offline must arrive.
STATUS_QOS = 1
#: Time allowed to `stop()` for flushing the outbox and publishing offline (s).
DEFAULT_STOP_TIMEOUT_S = 5.0

#: Share of the stop budget spent flushing the outbox before the offline status.
FLUSH_SHARE = 0.6


def package_version() -> str:
    """Version of the installed wmps-acq distribution, for the status payload."""
    try:
        return version("wmps-acq")
    except PackageNotFoundError:
        return "unknown"


class MqttPublisher:
    """Publishes poses, points, health and status of one service run.

    Usage::

        publisher = MqttPublisher(config.mqtt, run_id)
        publisher.start()                # spawns the connection task
        publisher.publish_pose(pose)     # non-blocking, from the event loop
        ...
        await publisher.stop()           # flush, offline status, disconnect

    `started` is the service start time reported in the status (default: now);
    `window` bounds the messages in flight on one connection.
    """

    def __init__(
        self,
        config: MqttConfig,
        run_id: str,
        *,
        started: datetime | None = None,
        window: int = DEFAULT_WINDOW,
    ) -> None:
        self.config = config
        self.run_id = run_id
        self.topics = Topics(config.topic_prefix)
        self.outbox = Outbox(config.outbox_size)
        self._started = started or datetime.now(UTC)
        self._window = window
        self._backoff = Backoff(config.reconnect_min_s, config.reconnect_max_s)
        self._tls = tls_context(config)
        self._task: asyncio.Task[None] | None = None
        #: The client of the current connection attempt (stop() may have to close it).
        self._client_now: aiomqtt.Client | None = None
        self._stop = asyncio.Event()
        self._link = LinkStatus()
        self._connections = 0
        self._flush_until = math.inf
        #: Set when this connection's own "online" came back from the broker (_watch).
        self._echoed = asyncio.Event()
        #: False while the broker has not echoed our online status (see the module doc).
        self.own_status_echoed = True
        self.published = 0
        self.reconnects = 0
        self.publish_errors = 0

    # ----------------------------------------------------------------- public API

    def start(self) -> None:
        """Spawn the connection task (call once, from a running event loop)."""
        if self._task is not None:
            msg = "MqttPublisher.start() called twice"
            raise RuntimeError(msg)
        self._task = asyncio.get_running_loop().create_task(self._run(), name="mqtt-publisher")

    @property
    def window(self) -> int:
        """Most messages handed to paho and not yet acknowledged, on one connection."""
        return self._window

    @property
    def running(self) -> bool:
        """True from start() until the connection task has ended (after stop())."""
        return self._task is not None and not self._task.done()

    @property
    def connected(self) -> bool:
        """True while a broker connection is up (online status published)."""
        return self._link.up

    async def wait_connected(self) -> None:
        """Return once connected (for start-up ordering and tests; no deadline here)."""
        await self._link.wait_up()

    async def wait_disconnected(self) -> None:
        """Return once no connection is up (for tests and supervision; no deadline here)."""
        await self._link.wait_down()

    def publish_encoded(self, kind: Literal["pose", "point"], name: str, payload: bytes) -> None:
        """Queue a pose or point payload already encoded as JSON (by a solver process)."""
        topic = self.topics.pose(name) if kind == "pose" else self.topics.point(name)
        self._enqueue(topic, payload)

    def publish_pose(self, pose: PosePayload) -> None:
        """Queue a pose for its object's topic at the configured QoS."""
        self._enqueue(self.topics.pose(pose.object), pose.to_json())

    def publish_point(self, point: PointPayload) -> None:
        """Queue a point position for its topic at the configured QoS."""
        self._enqueue(self.topics.point(point.name), point.to_json())

    def publish_health(self, health: HealthPayload) -> None:
        """Queue a health report; an older report still waiting is replaced."""
        message = OutgoingMessage(self.topics.health, health.to_json(), self.config.qos)
        self.outbox.put(message, conflate=True)

    def stats(self) -> PublisherStats:
        """Counters for the health payload."""
        return PublisherStats(
            connected=self.connected,
            published=self.published,
            dropped=self.outbox.dropped,
            rejected=self.outbox.rejected,
            reconnects=self.reconnects,
            publish_errors=self.publish_errors,
            outbox_depth=len(self.outbox),
            own_status_echoed=self.own_status_echoed,
        )

    async def stop(self, timeout_s: float = DEFAULT_STOP_TIMEOUT_S) -> None:
        """Flush the outbox, publish the retained offline status, disconnect.

        Bounded by `timeout_s`: what is not delivered by then stays undelivered
        (and the task is cancelled), so SIGTERM always ends the service. If the
        broker is unreachable, one last connection is tried within the same
        time to replace the retained "online" with "offline".
        """
        loop = asyncio.get_running_loop()
        # Flush for most of the budget; keep the rest for the offline status.
        self._flush_until = loop.time() + FLUSH_SHARE * timeout_s
        self._stop.set()
        task = self._task
        if task is None or task.done():
            return
        try:
            async with asyncio.timeout(timeout_s):
                await asyncio.shield(task)
        except TimeoutError:
            log.warning(
                "MQTT stop timed out after %.1f s, %d message(s) undelivered",
                timeout_s,
                len(self.outbox),
            )
            if self._client_now is not None:
                close_now(self._client_now)  # or leaving it waits for a DISCONNECT's turn
            task.cancel()
            # waited for, not awaited: a cancellation of stop() itself must go on up
            await asyncio.wait({task})

    # ----------------------------------------------------------------- internals

    def _set_connected(self, up: bool) -> None:
        self._link.set(up)

    def _enqueue(self, topic: str, payload: bytes) -> None:
        self.outbox.put(OutgoingMessage(topic, payload, self.config.qos))

    def _status(
        self,
        state: Literal["online", "offline"],
        reason: Literal["connected", "shutdown", "connection_lost"],
    ) -> bytes:
        return StatusPayload(
            state=state,
            reason=reason,
            run_id=self.run_id,
            version=package_version(),
            started=self._started,
            host=socket.gethostname(),
            pid=os.getpid(),
            topic_prefix=self.config.topic_prefix,
        ).to_json()

    def _client(self) -> aiomqtt.Client:
        """A new client for one connection attempt, its last will fixed now."""
        will = aiomqtt.Will(
            self.topics.status,
            self._status("offline", "connection_lost"),
            qos=STATUS_QOS,
            retain=True,
        )
        return make_client(self.config, will, self._tls, self._window)

    async def _run(self) -> None:
        """Connect, serve, and reconnect until stop() (the one connection loop)."""
        outage: Outage | None = None
        while True:
            up_since: float | None = None
            client = self._client_now = self._client()
            try:
                async with client:
                    up_since = time.monotonic()
                    if (lasted := restored_after(outage, up_since)) is not None:
                        log.info(
                            "MQTT connection to %s:%d restored after %.1f s",
                            self.config.host,
                            self.config.port,
                            lasted,
                        )
                    await self._serve(client)
                return
            except* Exception as group:
                if up_since is None:  # the attempt failed: nothing of it may stay open
                    close_now(client)
                # MqttError is the expected case; anything else is a bug that
                # must not end publishing for the rest of the run either.
                requeued, rejected = self.outbox.requeue()
                if rejected is not None:
                    log.warning(
                        "MQTT message on %s (%d bytes) given up: the broker closed the "
                        "connection each of the %d times it was sent alone (over the "
                        "broker's packet size limit?); counted in mqtt.rejected",
                        rejected.message.topic,
                        len(rejected.message.payload),
                        MAX_STRIKES,
                    )
                self._set_connected(False)
                self.publish_errors += 1
                _, unexpected = group.split(aiomqtt.MqttError)
                if unexpected is not None:
                    log.error("MQTT publisher failed unexpectedly", exc_info=unexpected)
                now = time.monotonic()
                outage, news = after_loss(outage, up_since, now, self._backoff)
                reasons = "; ".join(str(e) for e in exception_leaves(group))
                if news == "lost":
                    log.warning(
                        "MQTT connection to %s:%d lost or refused (%s); %d message(s) "
                        "requeued, retrying with backoff up to %.1f s",
                        self.config.host,
                        self.config.port,
                        reasons,
                        requeued,
                        self.config.reconnect_max_s,
                    )
                elif news == "dropped" and up_since is not None:
                    log.warning(
                        "MQTT connection to %s:%d dropped %.1f s after it was made (%s): "
                        "another client with client_id %r, or a broker limit? Retrying with "
                        "backoff up to %.1f s; further drops are counted (mqtt.reconnects)",
                        self.config.host,
                        self.config.port,
                        now - up_since,
                        reasons,
                        self.config.effective_client_id,
                        self.config.reconnect_max_s,
                    )
            if self._stop.is_set():
                return  # the last attempt, for the offline status, failed too
            with contextlib.suppress(TimeoutError):
                # an interruptible wait: stop() ends it and gets one last attempt
                async with asyncio.timeout(self._backoff.next_delay()):
                    await self._stop.wait()

    async def _serve(self, client: aiomqtt.Client) -> None:
        """One connection: online status, drain until stop, flush, offline status.

        The last attempt made by stop() skips "online": it is there to flush and
        to replace a stale retained "online" with "offline", not to blink.
        """
        self._echoed.clear()  # an echo counts for the connection it came on
        async with asyncio.TaskGroup() as tg:
            # Watching from the start: a connection lost while the online status or the
            # subscription waits for its acknowledgement is noticed at once (aiomqtt fails
            # neither; each would sit out its timeout, keepalive_s, publishing nothing).
            watcher = tg.create_task(self._watch(client))
            self._connections += 1
            if self._connections > 1:
                self.reconnects += 1
            if not self._stop.is_set():
                await client.publish(
                    self.topics.status,
                    self._status("online", "connected"),
                    STATUS_QOS,
                    retain=True,
                )
            await client.subscribe(self.topics.status, STATUS_QOS)
            self._set_connected(True)
            echo = None
            if not self._stop.is_set():
                echo = tg.create_task(self._expect_echo(client.timeout))
            pump = tg.create_task(self._pump(client))
            await self._stop.wait()
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout_at(self._flush_until):
                    await self.outbox.wait_empty()
            pump.cancel()  # also cancels sends still waiting for an ack
            watcher.cancel()
            if echo is not None:
                echo.cancel()
        self.outbox.requeue(lost=False)  # what was cut off stays countable in outbox_depth
        await client.publish(
            self.topics.status, self._status("offline", "shutdown"), STATUS_QOS, retain=True
        )
        self._set_connected(False)

    async def _watch(self, client: aiomqtt.Client) -> None:
        """Raise MqttError as soon as the connection is lost; keep our status true.

        The message iterator is the one public hook aiomqtt offers for a lost
        connection: it raises on disconnection. We subscribe only to our own
        status topic, to repair it: a last will can reach the broker *after*
        our "online" (the will of a half-open earlier connection, ours or a
        crashed predecessor's, that the broker drops only when we take the
        session over or its keepalive expires). Any "offline" seen while we are
        connected is therefore answered with "online" again, by a task of its own:
        the watcher goes on watching while it waits for the acknowledgement.
        """
        async with asyncio.TaskGroup() as republishing:
            async for message in client.messages:
                if not message.topic.matches(self.topics.status):
                    continue
                try:
                    status = StatusPayload.model_validate_json(message.payload)
                except ValidationError:
                    continue  # not a status this version understands: not ours to judge
                if status.state == "online" and status.run_id == self.run_id:
                    self._echo_seen()
                if status.state == "offline" and not self._stop.is_set():
                    log.info(
                        "stale offline status (run %s, %s) seen while connected: "
                        "republishing online",
                        status.run_id,
                        status.reason,
                    )
                    republishing.create_task(
                        client.publish(
                            self.topics.status,
                            self._status("online", "connected"),
                            STATUS_QOS,
                            retain=True,
                        )
                    )

    def _echo_seen(self) -> None:
        """Our "online" came back: the broker stores and delivers what we publish."""
        if self._echoed.is_set():
            return  # a later copy (a republished online) tells nothing new
        self._echoed.set()
        if not self.own_status_echoed:
            self.own_status_echoed = True
            log.info("MQTT: own status on %s echoed by the broker now", self.topics.status)
        else:
            log.debug("MQTT: own status on %s echoed by the broker", self.topics.status)

    async def _expect_echo(self, timeout_s: float) -> None:
        """Warn once if our retained "online" does not come back within `timeout_s`.

        Called once the SUBACK is in: the broker sends the topic's retained message
        right behind it, and delivers our publish live to our own subscription, so
        `timeout_s` (the client's bound on any acknowledgement) is ample. Either way
        it is the ACL: no echo while it refuses our publishes (and then every pose,
        point and health message is dropped though acknowledged) or only our reading
        them (they are delivered; our status is not seen, and its repair of a stale
        last will does not work). Logged on the change only, so a connection that
        keeps dropping does not repeat it; health keeps the current state.
        """
        with contextlib.suppress(TimeoutError):
            async with asyncio.timeout(timeout_s):
                await self._echoed.wait()
        if self._echoed.is_set() or not self.own_status_echoed:
            return
        self.own_status_echoed = False
        user = self.config.username
        log.warning(
            "MQTT: the broker did not echo this service's retained online status on %s "
            "within %.1f s of subscribing to it: its ACL refuses client %r%s publishing "
            "on %s/# (then poses, points and health are dropped although acknowledged "
            "and counted in mqtt.published), or refuses it reading them (then they are "
            "delivered); mqtt.own_status_echoed is false until the echo comes",
            self.topics.status,
            timeout_s,
            self.config.effective_client_id,
            f" (user {user!r})" if user else "",
            self.topics.prefix,
        )

    async def _pump(self, client: aiomqtt.Client) -> None:
        """Hand outbox entries to paho in order, at most `window` unacknowledged.

        The sends live in this task's own group, so cancelling the pump cancels
        them, and a failed send (connection gone) fails the pump.
        """
        window = asyncio.Semaphore(self._window)
        async with asyncio.TaskGroup() as sends:
            while True:
                await window.acquire()
                if self.outbox.probing:  # after a loss: one at a time, see outbox.py
                    await self.outbox.wait_idle()
                entry = self.outbox.take()
                while entry is None:
                    await self.outbox.wait_waiting()
                    entry = self.outbox.take()
                # A task's first step calls paho's publish, and tasks start in
                # creation order, so messages go out in outbox order.
                sends.create_task(self._send(client, entry, window))

    async def _send(
        self, client: aiomqtt.Client, entry: OutboxEntry, window: asyncio.Semaphore
    ) -> None:
        m = entry.message
        try:
            await client.publish(m.topic, m.payload, m.qos, m.retain, timeout=math.inf)
        finally:
            window.release()
        self.outbox.done(entry.key)
        self.published += 1
