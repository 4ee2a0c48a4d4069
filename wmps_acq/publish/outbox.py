"""The publisher's outbox: the single source of truth for what still has to be sent.

Why our own queue and not paho's: paho keeps a QoS 1 message that was
published while disconnected and sends it when the *same* client reconnects,
but loses it with a new client, and a retry from elsewhere then duplicates it
(guides/reliability.md). So a message lives here from `put()` until the broker
has accepted it (`done()`), and nowhere else counts:

- `take()` hands the oldest waiting message to the connection and marks it in
  flight, so it is sent at most once per connection;
- `done()` removes it once the broker acknowledged it (QoS 1) or paho wrote it
  (QoS 0);
- `requeue()` after a lost connection puts every in-flight message back at the
  front, in its original order, to be sent again on the next connection (at
  least once overall; subscribers drop duplicates by run_id/seq).

Bounded: `maxsize` counts waiting and in-flight messages. When full, `put()`
drops the oldest waiting message (in flight ones are on the wire already; only
if all are in flight does the oldest of those go), so the newest data always
gets in and memory stays flat during an outage. Drops are counted; an in-flight
message given up that the broker acknowledges after all is uncounted again
(it was delivered), one lost with its connection stays counted.

A message the broker will never take (one over its packet size limit: the
broker closes the connection instead of answering) must not hold up the ones
behind it for the rest of the run. So after a lost connection the outbox
*probes*: the entries that were in flight (the suspects) go out one at a time
until each has been acknowledged. A connection lost while a suspect is alone
on the wire is a strike against it; at `MAX_STRIKES` it is given up
(`rejected`, counted apart from the drops of a full outbox). An outage that
has nothing to do with the message strikes it at most once per outage, by
bad luck of timing, so only a message that kills connection after connection
reaches the cap.

Conflated messages (`put(..., conflate=True)`, used for health reports) keep
only the newest waiting message per topic: a stale report queued behind an
outage is worth nothing once a fresh one exists.

Not thread-safe: call it from the event loop that runs the publisher.
"""

from __future__ import annotations

import asyncio
from collections import deque
from dataclasses import dataclass


@dataclass(frozen=True, slots=True)
class OutgoingMessage:
    """One MQTT message as it will be published."""

    topic: str
    payload: bytes
    qos: int
    retain: bool = False


@dataclass(slots=True)
class OutboxEntry:
    """A message with the key that `done()` refers to (mutable: conflation swaps it)."""

    key: int
    message: OutgoingMessage
    conflate: bool
    #: Connections lost while this message was the only one on the wire.
    strikes: int = 0


#: Connections a message may take down, alone on the wire, before it is given up.
MAX_STRIKES = 3


class Outbox:
    """Bounded FIFO of waiting and in-flight messages; see the module docstring."""

    def __init__(self, maxsize: int) -> None:
        if maxsize < 1:
            msg = f"outbox size must be >= 1, got {maxsize}"
            raise ValueError(msg)
        self.maxsize = maxsize
        self.dropped = 0
        #: Messages given up after `MAX_STRIKES` (the broker would not take them).
        self.rejected = 0
        self._next_key = 0
        self._waiting: deque[OutboxEntry] = deque()
        self._in_flight: dict[int, OutboxEntry] = {}  # insertion order = send order
        #: Keys of in-flight messages given up (counted dropped) still on the connection.
        self._abandoned: set[int] = set()
        self._conflated: dict[str, OutboxEntry] = {}  # waiting conflated entries by topic
        #: Keys of the entries in flight at the last lost connection, not yet acknowledged.
        self._suspects: set[int] = set()
        self._has_waiting = asyncio.Event()
        self._empty = asyncio.Event()
        self._empty.set()
        self._idle = asyncio.Event()  # nothing in flight
        self._idle.set()

    def __len__(self) -> int:
        """Messages waiting or in flight."""
        return len(self._waiting) + len(self._in_flight)

    @property
    def waiting(self) -> int:
        """Messages not yet handed to the current connection."""
        return len(self._waiting)

    @property
    def in_flight(self) -> int:
        """Messages handed to the connection and not yet acknowledged."""
        return len(self._in_flight)

    @property
    def probing(self) -> bool:
        """True while entries that were in flight at a lost connection are unacknowledged:
        send one at a time, so that a connection lost again names its message."""
        return bool(self._suspects)

    def put(self, message: OutgoingMessage, *, conflate: bool = False) -> None:
        """Queue `message` (never blocks); drop the oldest message if the outbox is full."""
        if conflate:
            queued = self._conflated.get(message.topic)
            if queued is not None:
                queued.message = message  # keeps its place in the queue
                return
        if len(self) >= self.maxsize:
            self._drop_oldest()
        entry = OutboxEntry(self._next_key, message, conflate)
        self._next_key += 1
        self._waiting.append(entry)
        if conflate:
            self._conflated[message.topic] = entry
        self._has_waiting.set()
        self._empty.clear()

    def _drop_oldest(self) -> None:
        if self._waiting:
            entry = self._waiting.popleft()
            self._forget(entry)
            self._suspects.discard(entry.key)
        else:  # everything is in flight: give up on the oldest of those
            key = next(iter(self._in_flight))
            del self._in_flight[key]
            self._suspects.discard(key)
            self._abandoned.add(key)
        self.dropped += 1
        self._update_events()

    def take(self) -> OutboxEntry | None:
        """The oldest waiting entry, now marked in flight; None when nothing waits."""
        if not self._waiting:
            return None
        entry = self._waiting.popleft()
        self._forget(entry)
        self._in_flight[entry.key] = entry
        self._update_events()
        return entry

    def done(self, key: int) -> None:
        """The broker has the message `key`: forget it (unknown keys were dropped: ignored)."""
        if self._in_flight.pop(key, None) is not None:
            self._suspects.discard(key)
            self._update_events()
        elif key in self._abandoned:  # given up, but delivered after all: not a drop
            self._abandoned.discard(key)
            self.dropped -= 1

    def requeue(self, *, lost: bool = True) -> tuple[int, OutboxEntry | None]:
        """Put every in-flight entry back in front, in order.

        `lost`: the connection was lost (False: we cut it off, at stop). Returns how
        many were in flight, and the one of them this loss rejected (gone; see the
        module docstring), if any.
        """
        entries = list(self._in_flight.values())
        self._in_flight.clear()
        self._abandoned.clear()  # lost with the connection: they stay dropped
        rejected = self._strike(entries[0]) if lost and len(entries) == 1 else None
        for entry in reversed(entries):
            if entry is rejected:
                continue
            if entry.conflate and entry.message.topic in self._conflated:
                self._suspects.discard(entry.key)
                continue  # a newer report for this topic is already waiting
            self._waiting.appendleft(entry)
            if entry.conflate:
                self._conflated[entry.message.topic] = entry
            if lost:
                self._suspects.add(entry.key)
        self._update_events()
        return len(entries), rejected

    def _strike(self, entry: OutboxEntry) -> OutboxEntry | None:
        """A connection was lost with `entry` alone on the wire; the entry if that was
        its last strike (it is then gone), else None."""
        if entry.key not in self._suspects:
            return None  # alone by chance, not while probing
        entry.strikes += 1
        if entry.strikes < MAX_STRIKES:
            return None
        self._suspects.discard(entry.key)
        self.rejected += 1
        return entry

    async def wait_waiting(self) -> None:
        """Return once at least one message waits to be taken."""
        await self._has_waiting.wait()

    async def wait_idle(self) -> None:
        """Return once nothing is in flight."""
        await self._idle.wait()

    async def wait_empty(self) -> None:
        """Return once nothing waits and nothing is in flight (everything delivered)."""
        await self._empty.wait()

    def _forget(self, entry: OutboxEntry) -> None:
        """`entry` leaves the waiting queue (taken or dropped)."""
        if entry.conflate and self._conflated.get(entry.message.topic) is entry:
            del self._conflated[entry.message.topic]

    def _update_events(self) -> None:
        if self._waiting:
            self._has_waiting.set()
        else:
            self._has_waiting.clear()
        if len(self) == 0:
            self._empty.set()
        else:
            self._empty.clear()
        if self._in_flight:
            self._idle.clear()
        else:
            self._idle.set()
