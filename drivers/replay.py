"""Replay of a recording as if its inputs were live: same `Arrival`s, recorded host times.

Frames recorded with the same host time and source (one datagram, one serial
read) come back as one arrival. ``speed`` scales the recorded pacing: 1 is
real time, 10 ten times faster, 0 (or infinity) as fast as possible. The
frames are validated and decoded again with today's decoder, so the counters
of a replay are those a live run would have had. The file is read in a worker
thread in blocks (no disk I/O on the event loop). Damaged stretches inside the
file are skipped by the reader, which resumes after them (logged; what was
skipped is kept in ``error``); a file that cannot be read on (an I/O error)
ends the replay there, the error logged and kept in ``error``.
"""

from __future__ import annotations

import asyncio
import logging
import math
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any, ClassVar

from drivers.base import Arrival, LinkState, Transport
from drivers.recording import RecordedFrame, RecordingReader
from wmps_acq.errors import ConfigError, RecordingError
from wmps_acq.protocol.messages import Message
from wmps_acq.protocol.stream import frame_datagram

log = logging.getLogger(__name__)

#: Records read from disk per worker-thread call.
READ_BLOCK = 4096
#: In as-fast-as-possible mode, yield to the event loop every this many arrivals.
YIELD_EVERY = 256


class ReplayTransport(Transport):
    """Arrivals from the recording at ``path``, paced by ``speed`` (0 or inf: no pacing)."""

    kind: ClassVar[str] = "replay"

    def __init__(self, path: str | Path, speed: float = 1.0) -> None:
        if not (speed >= 0.0):  # also rejects NaN
            raise ConfigError(f"replay speed must be >= 0, got {speed}")
        super().__init__(f"replay:{path}")
        self.path = Path(path)
        self.speed = speed
        self.header: dict[str, Any] = {}
        self.truncated = False
        #: Why the file could not be read on (the replay ended there), None if it could.
        self._read_error: str | None = None
        self._reader: RecordingReader | None = None
        self._records: Iterator[RecordedFrame] | None = None
        self._block: list[RecordedFrame] = []
        self._next = 0
        self._origin: tuple[float, float] | None = None  # (recorded time, wall time) at start
        self._since_yield = 0

    @property
    def error(self) -> str | None:
        """Why the replay ended early (a read error), else what the reader skipped as
        damaged; None: neither."""
        if self._read_error is not None:
            return self._read_error
        return None if self._reader is None else self._reader.damage

    @property
    def _paced(self) -> bool:
        return 0.0 < self.speed < math.inf

    async def _open(self) -> None:
        self._reader = await asyncio.to_thread(RecordingReader, self.path)
        self.header = self._reader.header
        self._records = iter(self._reader)
        self._block, self._next, self._origin = [], 0, None
        self._read_error = None
        self.state = LinkState.OPEN

    async def _close(self) -> None:
        self._records = None
        self._block = []

    async def _peek(self) -> RecordedFrame | None:
        if self._next >= len(self._block):
            records = self._records
            if records is None:
                return None
            self._block, error = await asyncio.to_thread(_take, records, READ_BLOCK)
            self._next = 0
            if error is not None:  # the file cannot be read on: the replay ends there
                self._read_error = f"{error}; the replay ends there"  # (the next read ends it)
                log.error("%s: %s", self.name, self._read_error)
            if not self._block:
                self._exhausted()
                return None
        return self._block[self._next]

    def _exhausted(self) -> None:
        self._records = None
        self.truncated = self._reader is not None and self._reader.truncated
        if self.truncated:
            log.warning("%s: the recording ends in a cut record (skipped)", self.name)
        self.state = LinkState.CLOSED

    async def _recv_internal(self) -> Arrival | None:
        while True:
            first = await self._peek()
            if first is None:
                return None
            await self._pace(first.host_time_s)
            group = [first]
            self._next += 1
            while (following := await self._peek()) is not None and (
                following.host_time_s == first.host_time_s and following.source == first.source
            ):
                group.append(following)
                self._next += 1
            arrival = self._decode(group)
            if arrival is not None:
                return arrival

    async def _pace(self, recorded_s: float) -> None:
        if not self._paced:
            self._since_yield += 1
            if self._since_yield >= YIELD_EVERY:
                self._since_yield = 0
                await asyncio.sleep(0)  # let other tasks run; not a synchronisation
            return
        if self._origin is None:
            self._origin = (recorded_s, time.monotonic())
        delay = self._origin[1] + (recorded_s - self._origin[0]) / self.speed - time.monotonic()
        if delay > 0:
            await asyncio.sleep(delay)  # the pacing itself

    def _decode(self, group: list[RecordedFrame]) -> Arrival | None:
        source = group[0].source
        stats = self.input_stats(source)
        frames: list[bytes] = []
        messages: list[Message] = []
        self.accounting.set_time(group[0].host_time_s)  # as recorded: a moved id is handed over
        for record in group:
            valid = frame_datagram(record.frame, stats)
            frames.extend(valid)
            for frame in valid:
                message = self.accounting.decode(frame, source, stats)
                if message is not None:
                    messages.append(message)
        if not frames:
            return None
        return Arrival(group[0].host_time_s, source, frames, messages)

    def _extra_stats(self) -> dict[str, Any]:
        return {
            "path": str(self.path),
            "speed": self.speed,
            "truncated": self.truncated,
            "error": self.error,
        }


def _take(
    records: Iterator[RecordedFrame], n: int
) -> tuple[list[RecordedFrame], RecordingError | None]:
    """Up to ``n`` records, and the read error that stopped the file early (records before
    it kept)."""
    out: list[RecordedFrame] = []
    try:
        for record in records:
            out.append(record)
            if len(out) >= n:
                break
    except RecordingError as exc:
        return out, exc
    return out, None
