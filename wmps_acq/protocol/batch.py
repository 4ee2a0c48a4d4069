"""Batch WSP/1 decoding with numpy: the same results as `StreamFramer` + `FrameAccounting`.

The hot path receives many frames at once (a drained UDP queue, a recording).
Instead of a Python loop per frame it

1. finds every sync candidate in the buffer with one vectorised comparison,
2. classifies each (version, length, complete?) and checks the CRC of all
   complete ones per frame length with `crc16_rows`,
3. chains the accepted frames greedily as the scalar scanner would (an array
   comparison in the common case of back-to-back frames; a short loop over
   candidates only when frames overlap false syncs),
4. decodes SWEEP payloads by viewing them as a structured dtype derived from
   `Sweep.LAYOUT`, and accounts sequence numbers per processor with a
   vectorised in-order check (falling back to the scalar tracker on gaps,
   HELLOs or unattributable frames).

Equivalence with the scalar path is a tested property, not an assumption.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass, field, fields

import numpy as np
import numpy.typing as npt
from numpy.lib.stride_tricks import sliding_window_view

from wmps_acq.protocol.crc import crc16_rows
from wmps_acq.protocol.decode import Buffer, PayloadError, decode_payload
from wmps_acq.protocol.messages import (
    CRC_SIZE,
    HEADER_SIZE,
    MAX_PAYLOAD,
    MESSAGE_CLASSES,
    SYNC,
    VERSION,
    Heartbeat,
    Message,
    MessageType,
    Sweep,
)
from wmps_acq.protocol.stats import (
    NEWEST_EVENTS,
    FrameAccounting,
    InputStats,
    SequenceTracker,
    heartbeat_reading,
)

U8 = npt.NDArray[np.uint8]
I64 = npt.NDArray[np.int64]

_NUMPY_CODES = {"B": "u1", "H": "<u2", "I": "<u4", "Q": "<u8"}


def layout_dtype(cls: type[Message]) -> np.dtype[np.void]:
    """Packed little-endian structured dtype equal to ``cls.LAYOUT`` (dataclass field names)."""
    codes = cls.LAYOUT.format.lstrip("<")
    names = [f.name for f in fields(cls)]
    if len(codes) != len(names) or not set(codes) <= set(_NUMPY_CODES):
        raise TypeError(f"layout {cls.LAYOUT.format!r} of {cls.__name__} has no numpy equivalent")
    dtype = np.dtype([(n, _NUMPY_CODES[c]) for n, c in zip(names, codes, strict=True)])
    assert dtype.itemsize == struct.calcsize(cls.LAYOUT.format)
    return dtype


#: One SWEEP payload (30 bytes) as a numpy record.
SWEEP_DTYPE = layout_dtype(Sweep)
_SWEEP_SIZE = Sweep.LAYOUT.size


@dataclass(slots=True)
class FrameIndex:
    """Where the valid frames of a buffer are: parallel arrays, one entry per frame."""

    starts: I64
    sizes: I64
    consumed: int  # bytes of the buffer fully processed; the rest is an incomplete frame


def _classify(b: U8) -> tuple[I64, npt.NDArray[np.int8], I64]:
    """Sync candidates, their status (`_OK` ... `_BAD_CRC`) and claimed frame sizes."""
    n = len(b)
    pos = np.flatnonzero(b[:-1] == SYNC[0])
    pos = pos[b[pos + 1] == SYNC[1]]
    avail = n - pos
    last = n - 1
    # Gather header bytes with clipped indices, then mask what was not really there.
    version = np.take(b, np.minimum(pos + 2, last))
    length = np.take(b, np.minimum(pos + 4, last)).astype(np.int64)
    length |= np.take(b, np.minimum(pos + 5, last)).astype(np.int64) << 8
    sizes = length + (HEADER_SIZE + CRC_SIZE)
    has_ver = avail >= 3
    bad_ver = has_ver & (version != VERSION)
    has_len = has_ver & ~bad_ver & (avail >= HEADER_SIZE - 2)
    bad_len = has_len & (length > MAX_PAYLOAD)
    complete = has_len & ~bad_len & (avail >= sizes)
    status = np.full(len(pos), _INCOMPLETE, dtype=np.int8)
    status[bad_ver] = _BAD_VERSION
    status[bad_len] = _BAD_LENGTH
    present = np.flatnonzero(np.bincount(sizes[complete], minlength=1))
    for size in present.tolist():
        group = np.flatnonzero(complete & (sizes == size)) if len(present) > 1 else None
        starts = pos[group] if group is not None else pos[complete]
        rows = sliding_window_view(b, size)[starts]
        crc = rows[:, size - 2].astype(np.uint16) | (rows[:, size - 1].astype(np.uint16) << 8)
        good = crc16_rows(rows[:, 2 : size - 2]) == crc
        status[group if group is not None else complete] = np.where(good, _OK, _BAD_CRC)
    # An incomplete frame with a whole valid one after it (inside its span) is rejected as
    # a CRC error, as `StreamFramer` does, instead of waiting for its claimed length.
    ok_at = pos[status == _OK]
    if len(ok_at):
        status[(status == _INCOMPLETE) & (pos < ok_at[-1])] = _BAD_CRC
    return pos.astype(np.int64), status, sizes


_OK, _INCOMPLETE, _BAD_VERSION, _BAD_LENGTH, _BAD_CRC = range(5)


def locate_frames(data: Buffer, stats: InputStats) -> FrameIndex:
    """Stream-semantics framing of one buffer, vectorised; counts on ``stats`` as `StreamFramer`."""
    b = np.frombuffer(data, dtype=np.uint8)
    n = len(b)
    stats.bytes_in += n
    if n == 0:
        return FrameIndex(np.zeros(0, np.int64), np.zeros(0, np.int64), 0)
    pos, status, sizes = _classify(b)
    sig = np.flatnonzero((status == _OK) | (status == _INCOMPLETE))
    sig_pos = pos[sig]
    ok = status[sig] == _OK
    ends = sig_pos + np.where(ok, sizes[sig], 0)
    nxt = np.searchsorted(sig_pos, ends, side="left")
    chain, tail = _chain(sig, ok, nxt)
    starts = pos[chain]
    frame_sizes = sizes[chain]
    covered = int(starts[-1] + frame_sizes[-1]) if len(chain) else 0
    if tail >= 0:
        stop = int(pos[tail])
    elif b[n - 1] == SYNC[0] and covered <= n - 1:
        stop = n - 1
    else:
        stop = n
    _count_rejects(stats, pos, status, starts, starts + frame_sizes, stop)
    stats.frames_ok += len(chain)
    stats.bytes_skipped += stop - int(frame_sizes.sum())
    return FrameIndex(starts, frame_sizes, stop)


def _chain(sig: I64, ok: npt.NDArray[np.bool_], nxt: I64) -> tuple[I64, int]:
    """The greedy chain of the scalar scanner over significant candidates.

    Candidate k is *regular* when it is a valid frame directly followed by the next
    candidate; runs of regular candidates are taken in bulk, so the Python loop runs
    once per irregularity (a damaged stretch, a false sync inside a frame), not per frame.
    Returns the chained candidate indices and the incomplete candidate it stops at (-1).
    """
    m = len(sig)
    irregular = np.flatnonzero(~(ok & (nxt == np.arange(1, m + 1)))).tolist()
    pieces: list[I64] = []
    k, i, tail = 0, 0, -1
    while k < m:
        while i < len(irregular) and irregular[i] < k:
            i += 1
        j = irregular[i] if i < len(irregular) else m
        pieces.append(sig[k:j])
        if j >= m:
            break
        if not ok[j]:
            tail = int(sig[j])
            break
        pieces.append(sig[j : j + 1])
        k = int(nxt[j])
    chain = np.concatenate(pieces) if pieces else np.zeros(0, dtype=np.int64)
    return chain.astype(np.int64), tail


def _count_rejects(
    stats: InputStats, pos: I64, status: npt.NDArray[np.int8], starts: I64, ends: I64, stop: int
) -> None:
    """Count the rejected candidates the scalar scanner visits (outside frames, before stop)."""
    bad = (status >= _BAD_VERSION) & (pos < stop)
    if len(starts):
        j = np.searchsorted(starts, pos, side="right") - 1
        inside = (j >= 0) & (pos < ends[np.maximum(j, 0)])
        bad &= ~inside
    visited = status[bad]
    stats.bad_version += int(np.count_nonzero(visited == _BAD_VERSION))
    stats.bad_length += int(np.count_nonzero(visited == _BAD_LENGTH))
    stats.crc_errors += int(np.count_nonzero(visited == _BAD_CRC))


@dataclass(slots=True)
class BatchResult:
    """Decoded content of a batch: SWEEPs as a structured array, other messages as objects.

    ``sweeps[i]`` came from valid frame number ``sweep_frames[i]`` of the batch; ``others``
    holds (frame number, message) for HELLO/HEARTBEAT. Raw frames (unknown types included,
    for recording) are sliced only when `frames` is called.
    """

    sweeps: npt.NDArray[np.void]
    sweep_frames: I64
    others: list[tuple[int, Message]] = field(default_factory=list)
    spans: list[tuple[bytes, I64, I64]] = field(default_factory=list)  # (buffer, starts, sizes)

    @property
    def frame_count(self) -> int:
        return sum(len(starts) for _, starts, _ in self.spans)

    def frames(self) -> list[bytes]:
        """The valid frames of the batch, in order, as bytes."""
        out: list[bytes] = []
        for buf, starts, sizes in self.spans:
            spans = zip(starts.tolist(), sizes.tolist(), strict=True)
            out.extend(buf[s : s + z] for s, z in spans)
        return out

    def indexed_messages(self) -> list[tuple[int, Message]]:
        """(frame number, message) for every decoded message, in frame order."""
        slots: list[Message | None] = [None] * self.frame_count
        for i, message in self.others:
            slots[i] = message
        for i, row in zip(self.sweep_frames.tolist(), self.sweeps.tolist(), strict=True):
            slots[i] = Sweep(*row)
        return [(i, m) for i, m in enumerate(slots) if m is not None]

    def messages(self) -> list[Message]:
        """All decoded messages in frame order, as `Sweep` / `Hello` / `Heartbeat` objects."""
        if not self.others:
            return [Sweep(*row) for row in self.sweeps.tolist()]
        return [m for _, m in self.indexed_messages()]

    @classmethod
    def concatenate(cls, parts: list[BatchResult]) -> BatchResult:
        """One result for consecutive batches (frame numbers shift by the frames before)."""
        if len(parts) == 1:
            return parts[0]
        shifts = np.cumsum([0] + [p.frame_count for p in parts[:-1]]).tolist()
        merged = cls(
            np.concatenate([np.zeros(0, dtype=SWEEP_DTYPE)] + [p.sweeps for p in parts]),
            np.concatenate(
                [np.zeros(0, dtype=np.int64)]
                + [p.sweep_frames + k for p, k in zip(parts, shifts, strict=True)]
            ),
        )
        for part, shift in zip(parts, shifts, strict=True):
            merged.others.extend((i + shift, m) for i, m in part.others)
            merged.spans.extend(part.spans)
        return merged


def decode_located(
    data: bytes, index: FrameIndex, source: str, accounting: FrameAccounting, stats: InputStats
) -> BatchResult:
    """Decode and account the frames `locate_frames` found in ``data``."""
    b = np.frombuffer(data, dtype=np.uint8)
    starts = index.starts
    types = np.take(b, starts + 3)
    lengths = index.sizes - (HEADER_SIZE + CRC_SIZE)
    is_sweep = (types == MessageType.SWEEP) & (lengths >= _SWEEP_SIZE)
    sweep_frames = np.flatnonzero(is_sweep).astype(np.int64)
    if len(sweep_frames):
        rows = sliding_window_view(b, _SWEEP_SIZE)[starts[sweep_frames] + HEADER_SIZE]
        sweeps = rows.view(SWEEP_DTYPE).reshape(-1)
    else:
        sweeps = np.zeros(0, dtype=SWEEP_DTYPE)
    result = BatchResult(sweeps, sweep_frames, spans=[(data, starts, index.sizes)])
    known_full = is_sweep.copy()
    for msg_type, cls in MESSAGE_CLASSES.items():
        if msg_type != MessageType.SWEEP:
            known_full |= (types == msg_type) & (lengths >= cls.LAYOUT.size)
    if not known_full.all():
        _account_scalar(result, source, accounting, stats)
        return result
    for i in np.flatnonzero(~is_sweep).tolist():
        start = int(starts[i]) + HEADER_SIZE
        message = decode_payload(int(types[i]), memoryview(data)[start : start + lengths[i]])
        assert not isinstance(message, PayloadError)  # known, full-size types only here
        result.others.append((i, message))
    pids = np.take(b, starts + HEADER_SIZE).astype(np.int64)
    pids |= np.take(b, starts + HEADER_SIZE + 1).astype(np.int64) << 8
    seqs = np.take(b, starts + 6).astype(np.int64) | (np.take(b, starts + 7).astype(np.int64) << 8)
    _account_vectorised(pids, types, seqs, source, accounting, result)
    return result


def _account_scalar(
    result: BatchResult, source: str, accounting: FrameAccounting, stats: InputStats
) -> None:
    """Frame-by-frame accounting (the batch holds unknown types or short payloads)."""
    sweep_set = set(result.sweep_frames.tolist())
    discarded: list[int] = []
    for i, frame in enumerate(result.frames()):
        message = accounting.decode(frame, source, stats)
        if message is None:
            if i in sweep_set:  # a whole SWEEP decodes: another input holds its id
                discarded.append(i)
        elif i not in sweep_set:
            result.others.append((i, message))
    if discarded:
        _drop_sweeps(result, np.array(discarded, dtype=np.int64))


def _drop_sweeps(result: BatchResult, frame_numbers: I64) -> None:
    """Take the SWEEPs of ``frame_numbers`` out of ``result``'s decoded messages (their
    processor id is held by another input: `FrameAccounting.admit`); raw frames stay."""
    keep = ~np.isin(result.sweep_frames, frame_numbers)
    result.sweeps = result.sweeps[keep]
    result.sweep_frames = result.sweep_frames[keep]


def _frame_ticks(result: BatchResult) -> list[int | None]:
    """The processor timer each frame of ``result`` carries (SWEEP t_sync, HEARTBEAT ticks),
    None for a HELLO: what `FrameAccounting.decode` gives `SequenceTracker.observe`."""
    ticks: list[int | None] = [None] * result.frame_count
    t_sync = result.sweeps["t_sync"].tolist()
    for i, t in zip(result.sweep_frames.tolist(), t_sync, strict=True):
        ticks[i] = t
    for i, message in result.others:
        if isinstance(message, Heartbeat):
            ticks[i] = message.ticks
    return ticks


def _positions(sorted_frames: I64, wanted: I64) -> list[int]:
    """Where the frame numbers ``wanted`` are in ``sorted_frames`` (those that are there;
    a binary search each: there are few, one HEARTBEAT a second)."""
    at = np.searchsorted(sorted_frames, wanted)
    inside = at < len(sorted_frames)
    at = at[inside]
    found: list[int] = at[sorted_frames[at] == wanted[inside]].tolist()
    return found


class _Readings:
    """The HEARTBEATs' clock readings of one batch, by frame number, and the timers every
    frame carries (made once, only if a run has to be observed frame by frame)."""

    def __init__(self, result: BatchResult) -> None:
        self._result = result
        self.at: dict[int, int | None] = {
            i: heartbeat_reading(m) for i, m in result.others if isinstance(m, Heartbeat)
        }
        self.frames: I64 = np.fromiter(self.at, np.int64, len(self.at))  # ascending
        self._ticks: list[int | None] | None = None

    def note(self, tracker: SequenceTracker, frame: int) -> None:
        """Give ``tracker`` the reading of ``frame`` (just made its newest), if it is a
        HEARTBEAT."""
        if frame in self.at:
            tracker.clock_reading(self.at[frame])

    def ticks(self) -> list[int | None]:
        if self._ticks is None:
            self._ticks = _frame_ticks(self._result)
        return self._ticks


def _by_processor(pids: I64) -> list[tuple[int, slice | I64]]:
    """Each processor id of a batch with its frames (a slice where there is one id), in
    order of first appearance, as the scalar path creates their trackers."""
    if len(pids) and bool(np.all(pids == pids[0])):
        return [(int(pids[0]), slice(None))]
    unique, first = np.unique(pids, return_index=True)
    return [(pid, np.flatnonzero(pids == pid)) for pid in unique[np.argsort(first)].tolist()]


def _account_vectorised(
    pids: I64, types: U8, seqs: I64, source: str, accounting: FrameAccounting, result: BatchResult
) -> None:
    """Per-processor accounting; an in-order run is checked with one array comparison.

    HEARTBEATs give their trackers their clock readings at their place in the sequence,
    and the frames of a slow (frame by frame) run their timers, as `FrameAccounting.decode`
    does: the readings place frames after a long outage."""
    readings = _Readings(result)
    dropped: list[I64] = []
    for pid, sel in _by_processor(pids):
        own_types, own = types[sel], seqs[sel]
        # the frames' numbers in the batch
        frame_no: I64 = np.arange(len(pids), dtype=np.int64) if isinstance(sel, slice) else sel
        stats = accounting.processor(pid)
        if stats is None:
            accounting.untracked_frames += len(own)
            continue
        # frames of an id another input holds are discarded, up to one that takes it over
        if not accounting.admit(stats, source, int(own_types[0]) == MessageType.HELLO):
            later = (own_types[1:] == MessageType.HELLO).tolist()
            refused = 1 + accounting.admit_run(stats, source, later)
            dropped.append(frame_no[:refused])
            own_types, own, frame_no = own_types[refused:], own[refused:], frame_no[refused:]
            if not len(own):
                continue
        accounting.note_source(source, pid)
        counts = np.bincount(own_types, minlength=1)
        stats.frames.update({t: int(counts[t]) for t in np.flatnonzero(counts).tolist()})
        tracker = stats.sequence
        if tracker.last_seq is None:  # FIRST: the newest frame
            tracker.observe(int(own[0]), int(own_types[0]) == MessageType.HELLO)
            readings.note(tracker, int(frame_no[0]))
            own_types, own, frame_no = own_types[1:], own[1:], frame_no[1:]
        if not _observe_in_order(tracker, own_types, own, frame_no, readings):
            _observe_each(tracker, own_types, own, frame_no, readings)
    if dropped:
        gone = np.concatenate(dropped)
        _drop_sweeps(result, gone)
        gone_set = set(gone.tolist())
        result.others = [(i, m) for i, m in result.others if i not in gone_set]


def _observe_in_order(
    tracker: SequenceTracker, own_types: U8, own: I64, frame_no: I64, readings: _Readings
) -> bool:
    """Account a run of one processor's frames that only steps forward (a HELLO among them
    is no restart), each step within the window (no timer needed to place them): the
    in-order stretches are bulk-skipped, only the frames after a gap observed, each
    HEARTBEAT's reading noted. False, with nothing accounted, for any other run."""
    last = tracker.last_seq
    assert last is not None
    steps = np.diff(own, prepend=last) % _SEQ_MOD
    start_up = (own_types == MessageType.HELLO) & (own == 0)  # may be a restart
    if not bool(np.all((steps >= 1) & (steps <= tracker.window))) or start_up.any():
        return False
    beats = _positions(frame_no, readings.frames) if len(readings.frames) else []
    done = 0
    for g in sorted({*np.flatnonzero(steps > 1).tolist(), *beats}):
        tracker.skip_in_order(g - done)
        if steps[g] > 1:
            tracker.observe(int(own[g]))
        else:
            tracker.skip_in_order(1)
        done = g + 1
        readings.note(tracker, int(frame_no[g]))
    tracker.skip_in_order(len(own) - done)
    return True


def _observe_each(
    tracker: SequenceTracker, own_types: U8, own: I64, frame_no: I64, readings: _Readings
) -> None:
    """Account a run frame by frame, as `FrameAccounting.decode` does (with each frame's
    timer, and a HEARTBEAT's reading where it became the newest frame)."""
    ticks = readings.ticks()
    for i, seq, kind in zip(frame_no.tolist(), own.tolist(), own_types.tolist(), strict=True):
        event = tracker.observe(seq, kind == MessageType.HELLO, ticks[i])
        if event in NEWEST_EVENTS:
            readings.note(tracker, i)


_SEQ_MOD = 1 << 16

#: Bytes decoded per numpy pass: small enough for the working set to stay in cache.
CHUNK_BYTES = 1 << 20


class BatchDecoder:
    """`StreamFramer` + `FrameAccounting` semantics for large chunks of a byte stream."""

    def __init__(
        self,
        source: str,
        stats: InputStats | None = None,
        accounting: FrameAccounting | None = None,
    ) -> None:
        self.source = source
        self.stats = stats if stats is not None else InputStats()
        self.accounting = accounting if accounting is not None else FrameAccounting()
        self._pending = b""

    @property
    def buffered(self) -> int:
        """Bytes held back waiting for the rest of a frame (< one maximal frame)."""
        return len(self._pending)

    def feed(self, data: Buffer) -> BatchResult:
        """Decode ``data`` (after any held-back prefix) and account its frames."""
        view = memoryview(data).cast("B")
        steps = range(0, max(len(view), 1), CHUNK_BYTES)
        return BatchResult.concatenate(
            [self._feed_chunk(view[offset : offset + CHUNK_BYTES]) for offset in steps]
        )

    def _feed_chunk(self, chunk: memoryview) -> BatchResult:
        joined = self._pending + chunk.tobytes() if self._pending else chunk.tobytes()
        self.stats.bytes_in -= len(self._pending)  # counted when it first arrived
        index = locate_frames(joined, self.stats)
        self._pending = joined[index.consumed :]
        return decode_located(joined, index, self.source, self.accounting, self.stats)
