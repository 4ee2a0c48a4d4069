"""Framing of WSP/1 byte streams (serial) and datagrams (UDP), sans-IO (spec section 2).

`StreamFramer` follows the pymodbus framer idea: ``feed(data)`` returns the
complete valid frames found so far and keeps at most one incomplete frame
prefix. Recovery cases, exactly as the spec lists them:

* bytes before a sync (``A5 5A``) are skipped and counted;
* a sync followed by an unknown version, a length over 1024, or a frame whose
  CRC fails is discarded: scanning resumes at the byte after its sync (the
  ``5A``, which cannot itself start a sync), so a real frame hidden behind a
  false sync is never lost;
* a valid header whose frame is not complete yet waits for more bytes; where no
  more will come (`flush`, at a link break) it is discarded like a bad one, and the
  frames behind it are kept.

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

    def flush(self) -> list[bytes]:
        """The frames in what is held back, once no more bytes will come (the link broke).

        A sync whose frame cannot complete (line noise that looks like a header, or a
        frame cut by the break) would otherwise take the valid frames behind it down
        with it: it is counted truncated, scanning resumes at the byte after its sync as
        for any bad frame, and so on until nothing is left. The framer is empty after.
        """
        frames: list[bytes] = []
        work = bytes(self._pending)
        while len(work) > 1:
            self.stats.truncated += 1
            self.stats.bytes_skipped += 1
            work = work[1:]
            work = work[self._scan(work, frames) :]
        self.stats.bytes_skipped += len(work)  # a lone final A5
        self._pending = bytearray()
        return frames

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
                return start
            else:
                count_reject(stats, check)
                stats.bytes_skipped += 1
                pos = start + 1
        return pos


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
