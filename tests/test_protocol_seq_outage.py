"""Network outages longer than half a wrap of the 16-bit seq are counted as lost.

A processor sending the bench's small load (8 channels x 8 transmitters x 50 rev/s:
3,200 SWEEPs/s, a HEARTBEAT every 1 s, a HELLO every 10 s) passes 32,768 frames in
10 s. After a longer outage the next seq is nearer the newest one backwards (or a
wrap short): by the seq alone a 12 s outage counted 0 lost, 25,600 stale and a
restart, a 25 s one 14,464 lost of 80,000. The processor's timer in the frames says
how many wraps went by. Truth: the frames the test withholds (it built them).
"""

from __future__ import annotations

from functools import cache

import pytest

from wmps_acq.protocol import (
    BatchDecoder,
    FrameAccounting,
    Heartbeat,
    Hello,
    InputStats,
    Message,
    Sweep,
    encode_message,
)
from wmps_acq.protocol.datagram import decode_datagrams, decode_each
from wmps_acq.protocol.stats import ProcessorStats

TICK_HZ = 100_000_000
REV_PER_S = 50
CHANNELS = TRANSMITTERS = 8
PER_REV = CHANNELS * TRANSMITTERS  # 3,200 SWEEPs/s
OUTAGE_FROM_S = 3.0
AFTER_S = 3.0
PER_DATAGRAM = 16


@cache
def _run(
    outage_s: float, clock_step_s: float = 0.0, drop_every: int = 0
) -> tuple[list[bytes], int]:
    """The processor's frames, those of the outage (from 3 s) left out, and how many were
    left out. Seqs are assigned to every frame, sent or not. ``clock_step_s``: the timer
    jumps that far ahead at 3 s; ``drop_every``: from 3 s, one frame in that many is lost."""
    sent: list[bytes] = []
    withheld = 0
    seq = 0
    revs = int((OUTAGE_FROM_S + outage_s + AFTER_S) * REV_PER_S)
    for rev in range(revs):
        t = rev / REV_PER_S
        lost = OUTAGE_FROM_S <= t < OUTAGE_FROM_S + outage_s
        clock = t + (clock_step_s if t >= OUTAGE_FROM_S else 0.0)
        messages: list[Message] = []
        if rev % (10 * REV_PER_S) == 0:
            messages.append(Hello(1, 0x0100, TICK_HZ, CHANNELS))
        if rev % REV_PER_S == 0:
            messages.append(Heartbeat(1, int(clock * TICK_HZ) + 10_000, 0, 0))
        t_sync = int(clock * TICK_HZ) - TICK_HZ // REV_PER_S  # the revolution that just ended
        for k in range(PER_REV):
            tx, ch = divmod(k, CHANNELS)
            messages.append(
                Sweep(1, ch, tx, rev, max(t_sync, 0), 400_000, 900_000, 2_000_000, 3, 200)
            )
        for message in messages:
            if lost or (drop_every and t >= OUTAGE_FROM_S and seq % drop_every == 7):
                withheld += 1
            else:
                sent.append(encode_message(message, seq & 0xFFFF))
            seq += 1
    return sent, withheld


def _scalar(frames: list[bytes]) -> ProcessorStats:
    accounting = FrameAccounting()
    stats = InputStats()
    for frame in frames:
        accounting.decode(frame, "p1", stats)
    return accounting.processors[1]


def _datagrams(frames: list[bytes]) -> ProcessorStats:
    """The UDP driver's path (clean datagrams: the batch decoder)."""
    accounting = FrameAccounting()
    stats = InputStats()
    grams = [b"".join(frames[i : i + PER_DATAGRAM]) for i in range(0, len(frames), PER_DATAGRAM)]
    for k in range(0, len(grams), 64):
        decode_datagrams(grams[k : k + 64], "p1", accounting, stats)
    return accounting.processors[1]


def _kernel(frames: list[bytes]) -> ProcessorStats:
    """The compiled kernel alone (`decode_datagrams` takes it for datagrams that do not
    frame cleanly together)."""
    accounting = FrameAccounting()
    stats = InputStats()
    grams = [b"".join(frames[i : i + PER_DATAGRAM]) for i in range(0, len(frames), PER_DATAGRAM)]
    decode_each(grams, "p1", accounting, stats)
    return accounting.processors[1]


def _stream(frames: list[bytes]) -> ProcessorStats:
    decoder = BatchDecoder("p1")
    data = b"".join(frames)
    for k in range(0, len(data), 1 << 16):
        decoder.feed(data[k : k + (1 << 16)])
    return decoder.accounting.processors[1]


@pytest.mark.parametrize("outage_s", [5.0, 12.0, 25.0])
@pytest.mark.parametrize("path", [_scalar, _datagrams, _kernel, _stream])
def test_an_outage_of_any_length_is_counted_lost(outage_s: float, path: object) -> None:
    frames, withheld = _run(outage_s)
    assert withheld > 15_000
    assert callable(path)
    proc: ProcessorStats = path(frames)
    seq = proc.sequence
    assert (seq.lost, seq.stale, seq.restarts, seq.duplicates) == (withheld, 0, 0, 0)
    assert proc.frames[0x10] + proc.frames[0x01] + proc.frames[0x20] == len(frames)


def test_a_clock_step_turns_no_frame_within_the_window_into_a_wrap() -> None:
    """The timer places only frames more than the window from the newest: a processor
    clock that steps 25 s forward (a wrap and a half of frames by the rate) while 1 in
    100 frames is dropped leaves the gaps counted as they are."""
    frames, withheld = _run(0.0, clock_step_s=25.0, drop_every=100)
    assert withheld > 50
    for path in (_scalar, _datagrams, _kernel, _stream):
        seq = path(frames).sequence
        assert (seq.lost, seq.stale, seq.restarts) == (withheld, 0, 0), path.__name__
