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
usual size, takes a fused path (`decode_each`, compiled: `_datagram_kernel.pyx`):
header, payload and CRC read straight from the bytes, and the accounting straight
to the processor's counters (its lookup kept while frames stay with one
processor, an in-order run of seqs counted in bulk). That is what
`frame_datagram` + `FrameAccounting.decode` do for such a frame, without their
dozen calls per frame, which were most of the service's decoding cost. Every
other frame, valid or not, goes through those general functions, so there is one
definition of the receiver rules; the fused path only ever accepts frames they
accept.
"""

from __future__ import annotations

import numpy as np

from wmps_acq.protocol._datagram_kernel import decode_each as decode_each  # re-exported
from wmps_acq.protocol.batch import BatchResult, decode_located, locate_frames
from wmps_acq.protocol.messages import Message
from wmps_acq.protocol.stats import FrameAccounting, InputStats

DatagramContent = tuple[list[bytes], list[Message]]

#: The batch path costs ~0.25 ms per call whatever its size and ~1.1 us per frame (mostly
#: building the `Sweep` objects), the per-datagram path less than that per frame: below this
#: many bytes (~1600 frames, a backlog the live service rarely has) the latter wins.
BATCH_MIN_BYTES = 65536

_CLEAN_FIELDS = ("crc_errors", "bad_length", "bad_version", "bytes_skipped")


def decode_datagrams(
    datagrams: list[bytes], source: str, accounting: FrameAccounting, stats: InputStats
) -> list[DatagramContent]:
    """(valid frames, messages) of each datagram from one sender, in order, counted on ``stats``."""
    if len(datagrams) > 1 and sum(len(d) for d in datagrams) >= BATCH_MIN_BYTES:
        fast = _decode_clean(datagrams, source, accounting, stats)
        if fast is not None:
            return fast
    return decode_each(datagrams, source, accounting, stats)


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
