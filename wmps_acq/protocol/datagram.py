"""Decoding many UDP datagrams of one sender at once, with per-datagram semantics (spec 2).

The spec's datagram rule (a bad frame discards the rest of its datagram only)
differs from the stream rule, so datagrams cannot simply be concatenated.
But when the concatenation frames *cleanly* under stream rules (no byte
skipped, nothing rejected, nothing left over, and every datagram boundary is a
frame boundary), both rules give the same frames; then the vectorised batch
path decodes all of them in one go. Otherwise, and for batches too small to
repay the batch path's fixed cost, each datagram is decoded alone.

Datagram by datagram is the live service's usual case (a sender's batch is
1-8 datagrams of ~8 frames), so its common frame, a whole valid SWEEP of the
usual size, takes a fused path: one `struct` unpack reads header, payload and
CRC, one `binascii.crc_hqx` checks it, and the accounting goes straight to the
processor's counters (its lookup kept while frames stay with one processor, an
in-order run of seqs counted in bulk). That is what `frame_datagram` +
`FrameAccounting.decode` do for such a frame, without their dozen calls per
frame, which were most of the service's decoding cost. Every other frame, valid
or not, goes through those general functions, so there is one definition of the
receiver rules; the fused path only ever accepts frames they accept.
"""

from __future__ import annotations

import binascii
import struct
from collections.abc import Sequence

import numpy as np

from wmps_acq.protocol.batch import BatchResult, decode_located, locate_frames
from wmps_acq.protocol.decode import Buffer, FrameCheck, check_frame
from wmps_acq.protocol.messages import (
    CRC_SIZE,
    HEADER_SIZE,
    SYNC,
    VERSION,
    Message,
    MessageType,
    Sweep,
)
from wmps_acq.protocol.stats import FrameAccounting, InputStats, ProcessorStats
from wmps_acq.protocol.stream import count_reject

DatagramContent = tuple[list[bytes], list[Message]]

#: The batch path costs ~0.25 ms per call whatever its size and ~1.1 us per frame (mostly
#: building the `Sweep` objects), the per-datagram path ~1.1 us per frame: below this many
#: bytes (~1600 frames, a backlog the live service rarely has) the latter wins.
BATCH_MIN_BYTES = 65536

_CLEAN_FIELDS = ("crc_errors", "bad_length", "bad_version", "bytes_skipped")

#: A whole SWEEP frame with the usual 30-byte payload in one unpack: sync + version + type,
#: length, seq, `Sweep`'s fields in order, CRC (all little-endian and unpadded, as on the wire).
_SWEEP_FRAME = struct.Struct("<4sHH" + Sweep.LAYOUT.format.lstrip("<") + "H")
_SWEEP_FRAME_SIZE = _SWEEP_FRAME.size
_SWEEP_PREFIX = SYNC + bytes([VERSION, MessageType.SWEEP])
_SWEEP_PAYLOAD = Sweep.LAYOUT.size
_SWEEP_CRC_END = HEADER_SIZE + _SWEEP_PAYLOAD  # the CRC covers [2, this)
_SWEEP_TYPE = int(MessageType.SWEEP)  # a plain int key in `ProcessorStats.frames`
assert _SWEEP_FRAME_SIZE == HEADER_SIZE + _SWEEP_PAYLOAD + CRC_SIZE


def decode_datagrams(
    datagrams: list[bytes], source: str, accounting: FrameAccounting, stats: InputStats
) -> list[DatagramContent]:
    """(valid frames, messages) of each datagram from one sender, in order, counted on ``stats``."""
    if len(datagrams) > 1 and sum(len(d) for d in datagrams) >= BATCH_MIN_BYTES:
        fast = _decode_clean(datagrams, source, accounting, stats)
        if fast is not None:
            return fast
    return decode_each(datagrams, source, accounting, stats)


def decode_each(
    datagrams: Sequence[Buffer], source: str, accounting: FrameAccounting, stats: InputStats
) -> list[DatagramContent]:
    """Each datagram alone: `frame_datagram`, then `FrameAccounting.decode` of each frame,
    with whole valid SWEEPs on the fused path."""
    out: list[DatagramContent] = []
    unpack, crc_hqx = _SWEEP_FRAME.unpack_from, binascii.crc_hqx
    # The processor of the previous fused SWEEP (consecutive frames nearly always share it,
    # across datagrams too) and its in-order run: `run` frames with the seqs after its
    # tracker's newest one, not yet counted (`_count_run` adds them, as that many in-order
    # `observe` calls would; nothing else reads the counters before it does).
    pid_cached = -1
    proc: ProcessorStats | None = None
    run = 0
    expect = -1
    for data in datagrams:
        if not isinstance(data, bytes):  # frames are slices of it, and must be bytes
            data = bytes(data)
        end = len(data)
        stats.datagrams += 1
        stats.bytes_in += end
        frames: list[bytes] = []
        messages: list[Message] = []
        add_frame, add_message = frames.append, messages.append
        pos = 0
        while pos < end:
            if end - pos >= _SWEEP_FRAME_SIZE:
                f = unpack(data, pos)
                if (
                    f[0] == _SWEEP_PREFIX
                    and f[1] == _SWEEP_PAYLOAD
                    and crc_hqx(data[pos + 2 : pos + _SWEEP_CRC_END], 0xFFFF) == f[13]
                ):
                    add_frame(data[pos : pos + _SWEEP_FRAME_SIZE])
                    add_message(Sweep(*f[3:13]))
                    pos += _SWEEP_FRAME_SIZE
                    if f[2] == expect and f[3] == pid_cached:
                        run += 1
                        expect = (expect + 1) & 0xFFFF
                        continue
                    if run:
                        _count_run(proc, run)
                        run = 0
                    pid = f[3]
                    if pid != pid_cached:
                        pid_cached = pid
                        proc = accounting.processor(pid)
                        if proc is not None:
                            accounting.note_source(source, pid)
                    if proc is None:
                        accounting.untracked_frames += 1
                        expect = -1
                    else:
                        proc.frames[_SWEEP_TYPE] += 1
                        tracker = proc.sequence
                        tracker.observe(f[2])
                        last = tracker.last_seq
                        expect = -1 if last is None else (last + 1) & 0xFFFF
                    continue
            if run:  # the general path may account this processor too: count the run first
                _count_run(proc, run)
                run = 0
            expect = -1
            check, size = check_frame(data, pos)
            if check is not FrameCheck.OK:
                count_reject(stats, check)
                stats.bytes_skipped += end - pos
                break
            frame = data[pos : pos + size]
            add_frame(frame)
            pos += size
            message = accounting.decode(frame, source, stats)
            if message is not None:
                add_message(message)
        stats.frames_ok += len(frames)
        out.append((frames, messages))
    if run:
        _count_run(proc, run)
    return out


def _count_run(proc: ProcessorStats | None, run: int) -> None:
    """Account ``run`` in-order SWEEPs of ``proc`` (which `decode_each` has seen)."""
    assert proc is not None
    proc.frames[_SWEEP_TYPE] += run
    proc.sequence.skip_in_order(run)


def _decode_clean(
    datagrams: list[bytes], source: str, accounting: FrameAccounting, stats: InputStats
) -> list[DatagramContent] | None:
    joined = b"".join(datagrams)
    trial = InputStats()
    index = locate_frames(joined, trial)
    sizes = [len(d) for d in datagrams]
    if index.consumed != len(joined) or any(getattr(trial, n) for n in _CLEAN_FIELDS):
        return None
    offsets = np.cumsum([0, *sizes[:-1]])
    at = np.searchsorted(index.starts, offsets)
    # every datagram must start a frame (this also rules out empty datagrams)
    if 0 in sizes or at[-1] >= len(index.starts) or not (index.starts[at] == offsets).all():
        return None
    stats.datagrams += len(datagrams)
    stats.bytes_in += trial.bytes_in
    stats.frames_ok += trial.frames_ok
    result: BatchResult = decode_located(joined, index, source, accounting, stats)
    owner = (np.searchsorted(offsets, index.starts, side="right") - 1).tolist()
    out: list[DatagramContent] = [([], []) for _ in datagrams]
    for frame, k in zip(result.frames(), owner, strict=True):
        out[k][0].append(frame)
    for i, message in result.indexed_messages():
        out[owner[i]][1].append(message)
    return out
