"""Shared machinery of push-style transports: O(1) delivery, decoding in the consumer.

I/O callbacks (``datagram_received``, ``data_received``, a virtual link) only
append the raw bytes with their host receive time to a bounded queue; a full
queue drops the chunk and counts it (the reliability guide: a slow handler
must not make the kernel drop datagrams silently, so the handler stays
trivially cheap). `recv` decodes whatever is queued in one go, which lets UDP
use the vectorised batch path when many datagrams are waiting.

The accounting is told each chunk's host receive time (a processor id moves to a
new input only after its old one has been silent: `ProcessorClaims`), and what it
reports of processor ids (a second input sending a held id, an id moving) is
logged here, once per event: the accounting itself does no I/O.
"""

from __future__ import annotations

import asyncio
import logging
import time
from collections import deque
from enum import Enum
from typing import Any

from drivers.base import Arrival, Transport
from wmps_acq.protocol.datagram import decode_datagrams
from wmps_acq.protocol.messages import Heartbeat, Message
from wmps_acq.protocol.stats import ClaimEvent, InputStats
from wmps_acq.protocol.stream import StreamFramer

log = logging.getLogger(__name__)

#: Raw chunks decoded per `recv` wake-up at most (bounds the latency of one decoding pass).
DRAIN_LIMIT = 4096
#: Senders with counters of their own; the rest are counted together as ".../other".
MAX_PEERS = 256
#: Datagrams of one sender that were queued together within this many seconds of the first
#: form one `Arrival` (its host time is the first one's): per-arrival overhead is what limits
#: throughput, and a millisecond is far below any deadline that uses host time. A datagram
#: holding a HEARTBEAT starts an arrival of its own: its receive time is a sample of the
#: processor's clock against the host's (`assembler.host_clock`), which the first one's
#: would have made up to this much early.
COALESCE_S = 1e-3


class Framing(Enum):
    """How the bytes of one peer are cut into frames (spec section 2, Transports)."""

    STREAM = "stream"  # serial: frames back to back, resynchronise on corruption
    DATAGRAM = "datagram"  # UDP: whole frames per datagram, a bad frame ends its datagram


class QueuedTransport(Transport):
    """A transport fed by `_deliver` from I/O callbacks (on the event-loop thread)."""

    def __init__(self, name: str, framing: Framing, queue_limit: int) -> None:
        super().__init__(name)
        self.framing = framing
        self.queue_limit = queue_limit
        self.queue_drops = 0
        self.queue_high_water = 0
        # (host time s, peer, bytes); bytes None marks a link break for that peer
        self._raw: deque[tuple[float, str, bytes | None]] = deque()
        self._ready: deque[Arrival] = deque()
        self._framers: dict[str, StreamFramer] = {}
        self._wakeup = asyncio.Event()
        self._ended = False

    def _deliver(self, data: bytes, peer: str = "") -> None:
        """Queue one received chunk; O(1). Never raises."""
        raw = self._raw
        if len(raw) >= self.queue_limit:
            self.queue_drops += 1
            return
        raw.append((time.monotonic(), peer, data))
        if len(raw) > self.queue_high_water:
            self.queue_high_water = len(raw)
        if not self._wakeup.is_set():
            self._wakeup.set()

    def _link_broken(self, peer: str = "") -> None:
        """Mark that the byte stream of ``peer`` was interrupted (its partial frame is void)."""
        self._raw.append((time.monotonic(), peer, None))
        self._wakeup.set()

    def _end(self) -> None:
        """No more data will come: `recv` returns None once the queue is drained."""
        self._ended = True
        self._wakeup.set()

    def _restart(self) -> None:
        self._ended = False

    async def _recv_internal(self) -> Arrival | None:
        while True:
            if self._ready:
                return self._ready.popleft()
            if self._raw:
                self._decode_queued()
                continue
            if self._ended:
                return None
            self._wakeup.clear()
            await self._wakeup.wait()

    def _decode_queued(self) -> None:
        items = [self._raw.popleft() for _ in range(min(len(self._raw), DRAIN_LIMIT))]
        if self.framing is Framing.STREAM:
            self._decode_stream(items)
        else:
            self._decode_datagrams(items)
        for event in self.accounting.take_events():
            self._log_claim(event)

    def _log_claim(self, event: ClaimEvent) -> None:
        """One line for an event of `ProcessorClaims` (each is reported once)."""
        pid = event.processor_id
        if event.kind == "conflict":
            log.warning(
                "%s: processor %d is sent from two sources: %s (kept: it sent the id first)"
                " and %s (its frames are discarded, counted in health processors.%d"
                " conflict_frames); two processors configured with one processor_id?",
                self.name,
                pid,
                event.source,
                event.other,
                pid,
            )
        else:
            log.warning(
                "%s: processor %d now sends from %s (its HELLO came after %.1f s without a"
                " frame from %s): taken as the same processor restarted at a new address",
                self.name,
                pid,
                event.source,
                event.silent_s or 0.0,
                event.other,
            )

    def _stats_key(self, peer: str) -> str:
        """Counters key of ``peer``; senders beyond `MAX_PEERS` share one (spoofed source
        addresses must not grow memory without bound)."""
        if not peer:
            return self.name
        key = f"{self.name}/{peer}"
        if key in self.inputs or len(self.inputs) < MAX_PEERS:
            return key
        return f"{self.name}/other"

    def _decode_stream(self, items: list[tuple[float, str, bytes | None]]) -> None:
        for host_time_s, peer, data in items:
            framer = self._framers.get(peer)
            if framer is None:
                stats = self.input_stats(self._stats_key(peer))
                if len(self._framers) >= MAX_PEERS:  # no stream state for yet another peer
                    stats.bytes_in += len(data or b"")
                    stats.bytes_skipped += len(data or b"")
                    continue
                framer = self._framers[peer] = StreamFramer(stats)
            if data is None:  # a link break: what was held back will never complete
                framer.end()
                continue
            frames = framer.feed(data)
            if frames:
                self._ready.append(self._arrival(host_time_s, peer, frames, framer.stats))

    def _arrival(
        self, host_time_s: float, peer: str, frames: list[bytes], stats: InputStats
    ) -> Arrival:
        key = self._stats_key(peer)
        self.accounting.set_time(host_time_s)
        messages: list[Message] = []
        for frame in frames:
            message = self.accounting.decode(frame, key, stats)
            if message is not None:
                messages.append(message)
        return Arrival(host_time_s, self.name, frames, messages, peer)

    def _decode_datagrams(self, items: list[tuple[float, str, bytes | None]]) -> None:
        by_peer: dict[str, list[int]] = {}
        for i, (_, peer, _data) in enumerate(items):
            by_peer.setdefault(peer, []).append(i)
        out: list[tuple[int, Arrival]] = []
        for peer, indices in by_peer.items():
            key = self._stats_key(peer)
            datagrams = [items[i][2] or b"" for i in indices]
            self.accounting.set_time(items[indices[0]][0])
            decoded = decode_datagrams(datagrams, key, self.accounting, self.input_stats(key))
            run: Arrival | None = None
            for i, (frames, messages) in zip(indices, decoded, strict=True):
                host_time_s = items[i][0]
                if (
                    run is not None
                    and host_time_s - run.host_time_s <= COALESCE_S
                    and not any(isinstance(m, Heartbeat) for m in messages)
                ):
                    run.frames.extend(frames)
                    run.messages.extend(messages)
                elif frames:
                    run = Arrival(host_time_s, self.name, frames, messages, peer)
                    out.append((i, run))
        out.sort(key=lambda item: item[0])
        self._ready.extend(a for _, a in out)

    def _extra_stats(self) -> dict[str, Any]:
        return {
            "queue_limit": self.queue_limit,
            "queue_drops": self.queue_drops,
            "queue_high_water": self.queue_high_water,
        }
