"""Counters for what arrives on an input and from each processor (spec section 2).

Two owners, because two kinds of failure exist:

* `InputStats`, per input (a serial port, a UDP source address): frames that
  failed before their payload could be read (bad CRC, length, version) cannot
  be attributed to a processor, and neither can the bytes skipped while
  re-synchronising.
* `ProcessorStats`, per processor id: valid frames by type, unknown types and
  short payloads, and the sequence accounting (`SequenceTracker`).

`FrameAccounting` ties them together: it turns CRC-valid frames into typed
messages and updates the counters. It is pure logic (no clock, no I/O).
"""

from __future__ import annotations

import struct
from collections import Counter
from dataclasses import asdict, dataclass, field
from enum import Enum
from typing import Any

from wmps_acq.protocol.decode import Buffer, PayloadError, decode_payload, frame_fields
from wmps_acq.protocol.messages import (
    MESSAGE_CLASSES,
    Heartbeat,
    HeartbeatStatus,
    Hello,
    Message,
    MessageType,
    Sweep,
)

_SEQ_MOD = 1 << 16
_HALF = _SEQ_MOD // 2
_PROCESSOR_ID = struct.Struct("<H")
#: Processors tracked per accounting. Each costs up to a reorder window of memory, so
#: forged frames with random processor ids must not be able to create them without bound.
MAX_PROCESSORS = 256
#: Inputs (UDP senders) remembered for attributing unknown types; same reason.
MAX_SOURCES = 1024


@dataclass(slots=True)
class InputStats:
    """Per-input counters (all in frames except where named bytes)."""

    bytes_in: int = 0
    datagrams: int = 0
    frames_ok: int = 0
    bytes_skipped: int = 0  # consumed bytes that were not part of a valid frame
    crc_errors: int = 0
    bad_length: int = 0
    bad_version: int = 0
    no_sync: int = 0  # datagram with something other than a frame where one should start
    truncated: int = 0  # datagram that ended inside a frame
    unknown_types: int = 0  # valid frames of unknown type from an input with several processors
    short_payloads: int = 0  # ... likewise for payloads too short to hold a processor id

    def as_dict(self) -> dict[str, int]:
        return asdict(self)


class SeqEvent(Enum):
    """How one frame's sequence number relates to what came before."""

    FIRST = "first"
    IN_ORDER = "in_order"
    GAP = "gap"  # frames were skipped (counted as lost until they arrive late)
    LATE = "late"  # a frame that had been counted lost arrived: its gap is filled again
    DUPLICATE = "duplicate"
    STALE = "stale"  # older than the reordering window: cannot tell late from duplicate
    RESTART = "restart"  # a HELLO that does not continue the sequence: tracking starts over


#: Events after which the frame observed is the newest one (a HEARTBEAT's reading then
#: dates the newest seq: `SequenceTracker.clock_reading`).
NEWEST_EVENTS = frozenset((SeqEvent.FIRST, SeqEvent.IN_ORDER, SeqEvent.GAP))


class SequenceTracker:
    """Lost/late/duplicate accounting for one processor's 16-bit, wrapping ``seq``.

    Sequence numbers are unwrapped to an ever-growing count; frames up to
    `window` behind the newest one are remembered as missing, so a late frame
    fills its gap (``lost`` goes down again). A HELLO resets tracking when its
    seq is more than `window` frames from the newest one, either way: within the
    window it is the in-order continuation (processors also send HELLO every
    10 s), a late frame, or a network duplicate of one received (delayed behind
    the frames that followed it: a restart taken for it would move the newest
    frame back, count those frames lost and their copies as new). A HELLO with
    seq 0 is a start-up's first frame (WSP/1) and resets tracking wherever it
    falls: after the restart of a processor whose seq was near the wrap it would
    otherwise look like a gap or a late frame. Not when it repeats this
    start-up's own first frame while that is within the window of the newest one
    (beyond, the same seq is a restart that came before the old sequence passed
    its start) and the frame after it goes on with the old sequence, nor when it
    merely continues an unbroken sequence (nothing is lost either way).

    The missing frames are one bit each of an integer `window` bits wide (bit i:
    the frame i + 1 before the newest), so memory is ``window`` bits and a frame
    costs a few operations on it whatever its seq: a gap is a shift and a mask,
    a late frame clears its bit. (A set of the missing seqs, filled and emptied
    one seq at a time, cost ~600 us a frame of random seqs: a forged or confused
    sender's 1,000 frames a second blocked the event loop.)

    Outages longer than half a wrap: a seq is taken as the nearest unwrapped value
    to the newest one, which is exact while fewer than 32,768 frames are missing
    (10 s at 3,200 frames/s). After a longer outage the next frame looks behind
    (stale) or a wrap short. So a frame whose seq is more than `window` from the
    newest, and which carries the processor's timer (a SWEEP's t_sync, a HEARTBEAT's
    ticks: ``ticks``), is placed by the processor's clock instead: its seq is
    expected at the last HEARTBEAT's seq plus the frame rate since the HEARTBEAT
    before (`clock_reading`) times the ticks since, and the wraps added are those
    that bring it nearest that expectation. The count is exact while the rate
    estimate is off by less than half a wrap over the outage (40 % over 25 s at
    3,200 frames/s). Within the window the seq is taken at face value: it is where
    reordering, duplicates and short gaps live, and a processor clock that steps
    must not turn the next frame into 65,536 lost ones. A processor's own timer,
    not the host's receive time: it counts only the processor's time (not a host
    stall with frames buffered in the socket), and it is in the frames.
    """

    def __init__(self, window: int = 1024) -> None:
        self.window = window
        self.lost = 0
        self.late = 0
        self.duplicates = 0
        self.stale = 0
        self.restarts = 0
        self._last: int | None = None  # unwrapped
        self._start = 0  # unwrapped seq of this start-up's first frame
        #: The last frame was a repeat of the start-up HELLO: a duplicate, or a restart
        #: that came before the sequence left the window (the next frame tells which).
        self._repeated_start = False
        #: Bit i set: the frame with unwrapped seq ``_last - 1 - i`` is missing (i < window).
        self._missing = 0
        self._bits = max(window, 0)
        self._full = (1 << self._bits) - 1  # the window's bits
        #: (unwrapped seq, ticks) of the newest HEARTBEAT, and the frames per tick from the
        #: one before to it (0.0: not known, the clock is not used).
        self._reading: tuple[int, int] | None = None
        self._rate = 0.0

    @property
    def last_seq(self) -> int | None:
        """The newest sequence number seen (wrapped to 0..65535), None before the first."""
        return None if self._last is None else self._last % _SEQ_MOD

    def observe(self, seq: int, is_hello: bool = False, ticks: int | None = None) -> SeqEvent:
        """Account one valid frame with sequence number ``seq`` (0..65535); ``ticks``: the
        processor timer it carries (SWEEP t_sync, HEARTBEAT ticks), None when it has none."""
        last = self._last
        if last is None:
            self._last = self._start = seq
            return SeqEvent.FIRST
        if seq == (last + 1) & 0xFFFF and not self._missing and self.window > 0:  # usual case
            self._last = last + 1
            self._repeated_start = False
            return SeqEvent.IN_ORDER
        if self._repeated_start:
            self._repeated_start = False
            if self._confirms_a_restart(seq, last):
                self.duplicates -= 1
                self._last = last = self._start = 0
                self._missing = 0
                self._forget_clock()
                self.restarts += 1
        delta = (seq - last) % _SEQ_MOD
        if delta >= _HALF:
            delta -= _SEQ_MOD
        if ticks is not None and self._rate and (delta > self.window or -delta > self.window):
            delta = self._by_clock(delta, ticks, last)
        if delta == 0:
            self.duplicates += 1
            return SeqEvent.DUPLICATE
        absolute = last + delta
        # WSP/1 section 3: a start-up's first frame is its HELLO, with seq 0 (section 4)
        start_up = is_hello and seq == 0
        # this start-up's own HELLO, repeated: only while it is within the reordering
        # window of the newest frame (a copy older than that is no network duplicate:
        # the processor restarted before its seq went past the old start's); and only
        # until the next frame says otherwise (`_confirms_a_restart`)
        if start_up and absolute == self._start and last - self._start <= self.window:
            self.duplicates += 1
            self._repeated_start = True
            return SeqEvent.DUPLICATE
        if delta < 0 and not start_up and self._is_missing(absolute):
            self._missing ^= 1 << (last - 1 - absolute)
            self.lost -= 1
            self.late += 1
            return SeqEvent.LATE
        if start_up or (is_hello and abs(delta) > self.window):
            self._last = self._start = seq
            self._missing = 0
            self._forget_clock()
            self.restarts += 1
            return SeqEvent.RESTART
        if delta < 0:
            if -delta <= self.window:
                self.duplicates += 1
                return SeqEvent.DUPLICATE
            self.stale += 1
            return SeqEvent.STALE
        return self._advance(absolute, delta)

    def _by_clock(self, delta: int, ticks: int, last: int) -> int:
        """``delta`` (a frame's nearest seq difference to the newest, beyond the window) plus
        the whole wraps that bring it nearest to where the processor's clock puts it."""
        assert self._reading is not None
        at_seq, at_ticks = self._reading
        expected = at_seq - last + self._rate * (ticks - at_ticks)  # frames after the newest
        return delta + round((expected - delta) / _SEQ_MOD) * _SEQ_MOD

    def clock_reading(self, ticks: int | None) -> None:
        """A HEARTBEAT that `observe` has just made the newest frame read the processor
        timer ``ticks``; None when it reports the clock unlocked (its timestamps cannot be
        trusted: the readings so far are forgotten). Two readings give the frame rate that
        places frames after an outage of more than half a wrap (class docstring)."""
        if ticks is None or self._last is None:
            self._forget_clock()
            return
        previous = self._reading
        self._reading = (self._last, ticks)
        if previous is None:
            return
        frames, elapsed = self._last - previous[0], ticks - previous[1]
        # a timer that went back, or no frame since: no rate until the next reading
        self._rate = frames / elapsed if frames > 0 and elapsed > 0 else 0.0

    def _forget_clock(self) -> None:
        self._reading = None
        self._rate = 0.0

    def _confirms_a_restart(self, seq: int, last: int) -> bool:
        """Whether ``seq``, the frame after a repeat of the start-up HELLO, shows that the
        repeat was a restart's: it is behind the newest frame and no frame missing from
        the old sequence (which a late frame would be), so it continues the HELLO's seq 0
        (a network duplicate of the HELLO is followed by the old sequence, going on)."""
        delta = (seq - last) % _SEQ_MOD
        if 0 < delta < _HALF:  # ahead of the newest: the old sequence goes on
            return False
        absolute = last + delta - (_SEQ_MOD if delta else 0)
        return 0 < seq <= self.window and not self._is_missing(absolute)

    def _is_missing(self, absolute: int) -> bool:
        """Whether the frame with unwrapped seq ``absolute`` is counted lost (and remembered)."""
        assert self._last is not None
        behind = self._last - 1 - absolute
        return behind >= 0 and bool(self._missing >> behind & 1)

    def _move_newest(self, count: int) -> None:
        """The newest frame moves ``count`` (>= 0) frames ahead: the missing bits move
        with it, those that leave the window are dropped."""
        assert self._last is not None
        self._last += count
        self._missing = (self._missing << count) & self._full if count < self._bits else 0

    def _advance(self, absolute: int, delta: int) -> SeqEvent:
        assert self._last is not None
        assert absolute == self._last + delta
        self.lost += delta - 1
        self._move_newest(delta)
        self._missing |= (1 << min(delta - 1, self._bits)) - 1  # those skipped, within the window
        return SeqEvent.GAP if delta > 1 else SeqEvent.IN_ORDER

    def skip_in_order(self, count: int) -> None:
        """Advance over ``count`` frames known to be in order (the batch path's fast case)."""
        self._move_newest(count)
        self._repeated_start = False  # the old sequence goes on: that HELLO was a duplicate


@dataclass(slots=True)
class ProcessorStats:
    """Per-processor counters; ``frames`` is keyed by message type (unknown types included)."""

    processor_id: int
    frames: Counter[int] = field(default_factory=Counter)
    unknown_types: int = 0
    short_payloads: int = 0
    sequence: SequenceTracker = field(default_factory=SequenceTracker)

    def as_dict(self) -> dict[str, Any]:
        seq = self.sequence
        return {
            "processor_id": self.processor_id,
            "frames": {_type_name(t): n for t, n in sorted(self.frames.items())},
            "unknown_types": self.unknown_types,
            "short_payloads": self.short_payloads,
            "lost": seq.lost,
            "late": seq.late,
            "duplicates": seq.duplicates,
            "stale": seq.stale,
            "restarts": seq.restarts,
            "last_seq": seq.last_seq,
        }


def heartbeat_reading(heartbeat: Heartbeat) -> int | None:
    """The timer reading a HEARTBEAT gives `SequenceTracker.clock_reading`: None while the
    processor reports its clock unlocked."""
    return None if heartbeat.status & HeartbeatStatus.CLOCK_UNLOCKED else heartbeat.ticks


def _type_name(msg_type: int) -> str:
    try:
        return MessageType(msg_type).name.lower()
    except ValueError:
        return f"0x{msg_type:02x}"


class FrameAccounting:
    """Valid frames to typed messages, with per-processor accounting.

    A frame is attributed to the processor id at payload offset 0 (where every
    WSP/1 message carries it). A frame whose processor cannot be read (unknown
    type, payload under 2 bytes) is attributed to the one processor its input
    has shown so far; when there is none or several, it is counted on the input.
    Attributing it matters: its ``seq`` is part of the processor's sequence.
    """

    def __init__(self, window: int = 1024, max_processors: int = MAX_PROCESSORS) -> None:
        self.window = window
        self.max_processors = max_processors
        self.processors: dict[int, ProcessorStats] = {}
        #: Valid frames of processors beyond `max_processors` (decoded, but not tracked).
        self.untracked_frames = 0
        self._by_source: dict[str, set[int]] = {}

    def processor(self, processor_id: int) -> ProcessorStats | None:
        """The counters of ``processor_id``; None when that would exceed `max_processors`."""
        stats = self.processors.get(processor_id)
        if stats is None:
            if len(self.processors) >= self.max_processors:
                return None
            stats = ProcessorStats(processor_id, sequence=SequenceTracker(self.window))
            self.processors[processor_id] = stats
        return stats

    def note_source(self, source: str, processor_id: int) -> None:
        """Record that ``source`` carries ``processor_id`` (for attributing unknown types)."""
        ids = self._by_source.get(source)
        if ids is None:
            if len(self._by_source) >= MAX_SOURCES:
                return
            ids = self._by_source[source] = set()
        if processor_id in self.processors:
            ids.add(processor_id)

    def decode(self, frame: Buffer, source: str, input_stats: InputStats) -> Message | None:
        """Decode one CRC-valid frame from ``source``; None when it carries no known message."""
        msg_type, seq, payload = frame_fields(frame)
        message = decode_payload(msg_type, payload)
        if isinstance(message, PayloadError):
            self._count_undecoded(message, msg_type, seq, source, payload, input_stats)
            return None
        stats = self.processor(message.processor_id)
        if stats is None:
            self.untracked_frames += 1
            return message
        self.note_source(source, message.processor_id)
        stats.frames[msg_type] += 1
        sequence = stats.sequence
        if isinstance(message, Sweep):
            sequence.observe(seq, False, message.t_sync)
        elif isinstance(message, Heartbeat):
            if sequence.observe(seq, False, message.ticks) in NEWEST_EVENTS:
                sequence.clock_reading(heartbeat_reading(message))
        else:
            sequence.observe(seq, isinstance(message, Hello))
        return message

    def _count_undecoded(
        self,
        error: PayloadError,
        msg_type: int,
        seq: int,
        source: str,
        payload: Buffer,
        input_stats: InputStats,
    ) -> None:
        if msg_type in MESSAGE_CLASSES and len(payload) >= _PROCESSOR_ID.size:
            stats = self.processor(_PROCESSOR_ID.unpack_from(payload)[0])
            if stats is None:
                self.untracked_frames += 1
                return
        else:
            ids = self._by_source.get(source, ())
            stats = self.processors[next(iter(ids))] if len(ids) == 1 else None
        if stats is None:
            if error is PayloadError.UNKNOWN_TYPE:
                input_stats.unknown_types += 1
            else:
                input_stats.short_payloads += 1
            return
        if error is PayloadError.UNKNOWN_TYPE:
            stats.unknown_types += 1
        else:
            stats.short_payloads += 1
        stats.frames[msg_type] += 1
        stats.sequence.observe(seq)

    def as_dict(self) -> dict[str, Any]:
        return {str(pid): s.as_dict() for pid, s in sorted(self.processors.items())}
