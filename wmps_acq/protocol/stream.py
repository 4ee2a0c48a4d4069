"""Framing of WSP/1 byte streams (serial) and datagrams (UDP), sans-IO (spec section 2).

`StreamFramer` follows the pymodbus framer idea: ``feed(data)`` returns the
complete valid frames found so far and keeps at most one incomplete frame
prefix. Recovery cases, exactly as the spec lists them:

* bytes before a sync (``A5 5A``) are skipped and counted;
* a sync followed by an unknown version, a length over 1024, or a frame whose
  CRC fails is discarded: scanning resumes at the byte after its sync (the
  ``5A``, which cannot itself start a sync), so a real frame hidden behind a
  false sync is never lost;
* a valid header whose frame is not complete yet waits for more bytes, unless a
  whole valid frame already starts inside the span it claims: on a byte stream a
  frame's bytes come back to back, so such a header was never a frame (line noise
  that looks like one) or was cut short, and it is discarded like a bad one at
  once instead of holding the frames behind it until its claimed length has gone
  by (up to 1 KiB, which on a quiet link is a long time); it counts as the CRC
  error it would be once its bytes were in. A real frame still
  arriving is never taken for one: that would need its own payload to hold a
  whole CRC-valid frame (a chance of about 2^-40 per byte of random payload);
* where no more bytes will come (`end`, at a link break) the frame waiting for
  them is counted truncated.

Each step of the loop either consumes at least one byte or stops with "need
more", and the buffer never holds more than one maximal frame (1034 bytes):
a stream of garbage cannot grow memory, a length field cannot make us wait for
more than 1 KiB.
"""

from __future__ import annotations

from wmps_acq.protocol.decode import Buffer, FrameCheck, check_frame
from wmps_acq.protocol.messages import MAX_FRAME, SYNC
from wmps_acq.protocol.stats import InputStats

#: Upper bound of the bytes a `StreamFramer` keeps between calls.
MAX_BUFFER = MAX_FRAME - 1


def count_reject(stats: InputStats, check: FrameCheck) -> None:
    """Count one rejected frame on its input."""
    if check is FrameCheck.BAD_CRC:
        stats.crc_errors += 1
    elif check is FrameCheck.BAD_LENGTH:
        stats.bad_length += 1
    elif check is FrameCheck.BAD_VERSION:
        stats.bad_version += 1
    elif check is FrameCheck.NO_SYNC:
        stats.no_sync += 1
    elif check is FrameCheck.NEED_MORE:
        stats.truncated += 1


class StreamFramer:
    """Valid frames out of a byte stream cut anywhere; never raises, bounded memory."""

    def __init__(self, stats: InputStats | None = None) -> None:
        self.stats = stats if stats is not None else InputStats()
        self._pending = bytearray()

    @property
    def buffered(self) -> int:
        """Bytes held back waiting for the rest of a frame (always <= MAX_BUFFER)."""
        return len(self._pending)

    def feed(self, data: Buffer) -> list[bytes]:
        """Consume ``data`` and return the complete valid frames, in stream order."""
        self.stats.bytes_in += len(data)
        if self._pending:
            self._pending += data
            work: bytes | bytearray = self._pending
        else:
            work = data if isinstance(data, bytes | bytearray) else bytes(data)
        frames: list[bytes] = []
        pos = self._scan(work, frames)
        self._pending = bytearray(work[pos:])
        return frames

    def end(self) -> None:
        """The stream ended (the link broke): what is held back will never complete.

        Nothing whole is ever held behind its head (the rule above), so all of it is a
        frame cut short: counted truncated, its bytes skipped. The framer starts afresh.
        """
        if self._pending:
            self.stats.truncated += 1
            self.stats.bytes_skipped += len(self._pending)
            self._pending = bytearray()

    def _scan(self, work: bytes | bytearray, frames: list[bytes]) -> int:
        """Decode from the start of ``work``; return where the unconsumed rest begins."""
        stats = self.stats
        end = len(work)
        pos = 0
        while pos < end:
            start = work.find(SYNC, pos)
            if start < 0:
                # keep a final A5: it may be the first half of a sync
                start = end - 1 if work[end - 1] == SYNC[0] else end
                stats.bytes_skipped += start - pos
                return start
            stats.bytes_skipped += start - pos
            check, size = check_frame(work, start)
            if check is FrameCheck.OK:
                frames.append(bytes(work[start : start + size]))
                stats.frames_ok += 1
                pos = start + size
            elif check is FrameCheck.NEED_MORE:
                if not _frame_inside(work, start):
                    return start
                # The CRC it would fail: its payload would hold a whole frame. Counted so
                # whether or not its claimed length has arrived yet (split-independent).
                stats.crc_errors += 1
                stats.bytes_skipped += 1
                pos = start + 1
            else:
                count_reject(stats, check)
                stats.bytes_skipped += 1
                pos = start + 1
        return pos


def _frame_inside(work: bytes | bytearray, start: int) -> bool:
    """Whether a whole valid frame starts after the sync at ``start`` (whose own frame is
    incomplete), i.e. inside the span that sync's header claims."""
    pos = work.find(SYNC, start + 2)
    while pos >= 0:
        if check_frame(work, pos)[0] is FrameCheck.OK:
            return True
        pos = work.find(SYNC, pos + 1)
    return False


def frame_datagram(data: Buffer, stats: InputStats) -> list[bytes]:
    """Valid frames of one datagram; a bad frame discards the rest of the datagram only."""
    stats.datagrams += 1
    stats.bytes_in += len(data)
    frames: list[bytes] = []
    pos = 0
    end = len(data)
    while pos < end:
        check, size = check_frame(data, pos)
        if check is not FrameCheck.OK:
            count_reject(stats, check)
            stats.bytes_skipped += end - pos
            break
        frames.append(bytes(data[pos : pos + size]))
        pos += size
    stats.frames_ok += len(frames)
    return frames
