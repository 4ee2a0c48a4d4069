"""Counters for what arrives on an input and from each processor (spec section 2).

Two owners, because two kinds of failure exist:

* `InputStats`, per input (a serial port, a UDP source address): frames that
  failed before their payload could be read (bad CRC, length, version) cannot
  be attributed to a processor, and neither can the bytes skipped while
  re-synchronising.
* `ProcessorStats`, per processor id: valid frames by type, unknown types and
  short payloads, and the sequence accounting (`SequenceTracker`).

`FrameAccounting` ties them together: it turns CRC-valid frames into typed
messages and updates the counters. `ProcessorClaims` keeps which input (UDP
source address, serial port) each processor id is taken from: a second sender of
one id (a copied processor configuration) is discarded and counted instead of
being mixed into the first one's stream. It is pure logic (no I/O; the host
time it needs for a processor that moves to a new address is given to it).
"""

from __future__ import annotations

import struct
from collections import Counter, deque
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from enum import Enum
from typing import Any, Literal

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
#: Host seconds without a frame of a processor id from the input that holds it after
#: which a HELLO from another input takes the id over (the processor restarted at a new
#: address): three HEARTBEAT periods (WSP/1: one a second), so that a processor that sends
#: nothing but HEARTBEATs (no transmitter in view) and loses two of them is not silent.
HANDOVER_SILENCE_S = 3.0
#: Other inputs named per processor id (counters, log); beyond, only counted.
MAX_RIVALS = 8
#: Claim events kept until the transport takes them (`FrameAccounting.take_events`).
MAX_EVENTS = 64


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

    def start_over(self) -> None:
        """Another sender took this processor id over (`ProcessorClaims`): its sequence
        has nothing to do with the old one, so tracking restarts at its next frame
        (counted a restart, as a HELLO that does not continue the sequence is)."""
        self._last = None
        self._start = 0
        self._repeated_start = False
        self._missing = 0
        self._forget_clock()
        self.restarts += 1

    def skip_in_order(self, count: int) -> None:
        """Advance over ``count`` frames known to be in order (the batch path's fast case)."""
        self._move_newest(count)
        self._repeated_start = False  # the old sequence goes on: that HELLO was a duplicate


@dataclass(slots=True)
class Claim:
    """Which input a processor id's frames are taken from (`ProcessorClaims`)."""

    source: str
    #: Admitted frames (at least one a decoding pass): another input that sends the id
    #: while this grows is a second processor with it, not the same one moved.
    seen: int = 0
    #: Host time of the last admitted frame; None when no time was given.
    last_s: float | None = None
    #: Other inputs that sent the id: ``seen`` at their first frame, and whether the
    #: holder has sent since (then they are rivals: two processors with one id).
    others: dict[str, tuple[int, bool]] = field(default_factory=dict)


@dataclass(frozen=True, slots=True)
class ClaimEvent:
    """What the transport logs once: a second input sending a held id (``conflict``:
    ``source`` keeps it, ``other``'s frames are discarded), or the id moving (``moved``:
    to ``source``, from ``other``, silent for ``silent_s``)."""

    kind: Literal["conflict", "moved"]
    processor_id: int
    source: str
    other: str
    silent_s: float | None = None


class ProcessorClaims:
    """One input per processor id: the first input that sends the id holds it.

    WSP/1 makes the processor id unique, and everything downstream (sequence
    accounting, clock sync, the assembler's grid, the poses) is keyed by it alone.
    Two processors sending one id (a copied configuration on the shop floor) would
    otherwise be one stream with two sequences and two clocks: lost, stale and
    restart counts that read like a network fault, doubted strobes, and the other
    body's poses published as this one's. So a frame of a held id from another
    input (another UDP source address, another serial port) is discarded and
    counted on its processor, and the pair is reported once (`ClaimEvent`).

    The first comer keeps the id, whichever body is the configured one: which is
    right the service cannot know; the log names both inputs. A processor that
    restarts at a new address (DHCP, a new source port) is still accepted: a HELLO
    from the new input takes the id over once the holder has been silent for
    `HANDOVER_SILENCE_S` of host time (the processor's own clock is of no use: the
    two senders' clocks are unrelated), unless that input is a proven rival, i.e.
    the holder went on sending after its first frame (a moved processor's old
    address is silent from then on). Any HELLO, not only a start-up's seq 0, so
    that a lost start-up HELLO costs one HELLO period (10 s), not the run. Without
    a host time (`now` None) there is no handover.

    One instance may be shared by the accountings of several transports (keyed by
    input names, which are unique), so that an id seen on two serial ports is caught too.
    """

    def __init__(self) -> None:
        #: Host receive time (s) of the frames being decoded; set by the transport.
        self.now: float | None = None
        self.claims: dict[int, Claim] = {}

    def claim(self, processor_id: int, source: str) -> Claim:
        """The claim of ``processor_id``; ``source`` holds it if nobody did."""
        claim = self.claims.get(processor_id)
        if claim is None:
            claim = self.claims[processor_id] = Claim(source)
        return claim


@dataclass(slots=True)
class ProcessorStats:
    """Per-processor counters; ``frames`` is keyed by message type (unknown types included)."""

    processor_id: int
    frames: Counter[int] = field(default_factory=Counter)
    unknown_types: int = 0
    short_payloads: int = 0
    sequence: SequenceTracker = field(default_factory=SequenceTracker)
    #: Valid frames of this id from an input other than the one holding it, discarded
    #: (`ProcessorClaims`), in all and by input (the first `MAX_RIVALS` inputs).
    conflict_frames: int = 0
    conflict_sources: dict[str, int] = field(default_factory=dict)
    #: Times the id moved to another input here (a restart at a new address).
    source_changes: int = 0
    #: Who holds the id (None until its first frame here).
    claim: Claim | None = None

    def as_dict(self) -> dict[str, Any]:
        seq = self.sequence
        return {
            "processor_id": self.processor_id,
            "source": None if self.claim is None else self.claim.source,
            "conflict_frames": self.conflict_frames,
            "conflict_sources": dict(self.conflict_sources),
            "source_changes": self.source_changes,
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

    def __init__(
        self,
        window: int = 1024,
        max_processors: int = MAX_PROCESSORS,
        claims: ProcessorClaims | None = None,
    ) -> None:
        self.window = window
        self.max_processors = max_processors
        self.processors: dict[int, ProcessorStats] = {}
        #: Valid frames of processors beyond `max_processors` (decoded, but not tracked).
        self.untracked_frames = 0
        self._by_source: dict[str, set[int]] = {}
        #: Which input holds each processor id (share one between transports: see there).
        self.claims = claims if claims is not None else ProcessorClaims()
        self._events: deque[ClaimEvent] = deque(maxlen=MAX_EVENTS)

    def set_time(self, host_time_s: float) -> None:
        """The host receive time of the frames decoded next (for `ProcessorClaims`)."""
        self.claims.now = host_time_s

    def take_events(self) -> list[ClaimEvent]:
        """The claim events since the last call (for the transport to log), oldest first."""
        events = list(self._events)
        self._events.clear()
        return events

    def admit(self, stats: ProcessorStats, source: str, is_hello: bool = False) -> bool:
        """Whether a valid frame of ``stats``' processor from ``source`` is taken (its input
        holds the id, or takes it over now); when not, it is counted discarded. Cheap for
        the holder (the per-frame case): a comparison and two attribute writes."""
        claim = stats.claim
        if claim is not None and claim.source == source:
            claim.seen += 1
            claim.last_s = self.claims.now
            return True
        return self._admit_other(stats, source, is_hello)

    def admit_run(self, stats: ProcessorStats, source: str, hellos: Sequence[bool]) -> int:
        """How many of consecutive frames of ``stats``' processor from ``source`` (a HELLO
        where ``hellos`` is true) are discarded: the leading ones, until one is taken
        (then all after it are: they come from the input that holds the id)."""
        for k, is_hello in enumerate(hellos):
            if self.admit(stats, source, is_hello):
                return k
        return len(hellos)

    def _admit_other(self, stats: ProcessorStats, source: str, is_hello: bool) -> bool:
        claims = self.claims
        claim = stats.claim = claims.claim(stats.processor_id, source)
        now = claims.now
        if claim.source == source:
            claim.seen += 1
            claim.last_s = now
            return True
        first = claim.others.get(source)
        rival = False
        if first is None:
            if len(claim.others) < MAX_RIVALS:
                claim.others[source] = (claim.seen, False)
            else:  # not remembered: cannot be shown not to be a rival
                rival = True
        else:
            rival = first[1] or claim.seen > first[0]
            if rival and not first[1]:
                claim.others[source] = (first[0], True)
                self._events.append(
                    ClaimEvent("conflict", stats.processor_id, claim.source, source)
                )
        silent = None if now is None or claim.last_s is None else now - claim.last_s
        if is_hello and not rival and silent is not None and silent >= HANDOVER_SILENCE_S:
            old = claim.source
            claim.others.pop(source, None)
            claim.source, claim.seen, claim.last_s = source, claim.seen + 1, now
            stats.source_changes += 1
            stats.sequence.start_over()
            self._events.append(ClaimEvent("moved", stats.processor_id, source, old, silent))
            return True
        stats.conflict_frames += 1
        counts = stats.conflict_sources
        if source in counts or len(counts) < MAX_RIVALS:
            counts[source] = counts.get(source, 0) + 1
        return False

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
        """Decode one CRC-valid frame from ``source``; None when it carries no known message
        or another input holds its processor id (`admit`)."""
        msg_type, seq, payload = frame_fields(frame)
        message = decode_payload(msg_type, payload)
        if isinstance(message, PayloadError):
            self._count_undecoded(message, msg_type, seq, source, payload, input_stats)
            return None
        stats = self.processor(message.processor_id)
        if stats is None:
            self.untracked_frames += 1
            return message
        is_hello = isinstance(message, Hello)
        if not self.admit(stats, source, is_hello):
            return None  # another input holds this processor id
        self.note_source(source, message.processor_id)
        stats.frames[msg_type] += 1
        sequence = stats.sequence
        if isinstance(message, Sweep):
            sequence.observe(seq, False, message.t_sync)
        elif isinstance(message, Heartbeat):
            if sequence.observe(seq, False, message.ticks) in NEWEST_EVENTS:
                sequence.clock_reading(heartbeat_reading(message))
        else:
            sequence.observe(seq, is_hello)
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
            if not self.admit(stats, source):  # a frame that cannot be read moves no id
                return  # another input holds this processor id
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
