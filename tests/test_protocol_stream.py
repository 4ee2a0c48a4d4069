"""Property tests of the stream and datagram framers and of the batch path's equivalence.

Streams are built from intact frames (every type, unknown ones and extra-long payloads
included) mixed with junk, bit-flipped frames and truncated frames, then cut at arbitrary
points. Truth is the list of intact frames that went in.
"""

from __future__ import annotations

import binascii
import itertools
from dataclasses import dataclass
from unittest.mock import patch

import hypothesis.strategies as st
import pytest
from hypothesis import HealthCheck, assume, example, given, settings

from wmps_acq.protocol import (
    MAX_BUFFER,
    BatchDecoder,
    FrameAccounting,
    Heartbeat,
    Hello,
    InputStats,
    Message,
    StreamFramer,
    Sweep,
    decode_datagrams,
    encode_frame,
    encode_message,
    frame_datagram,
)
from wmps_acq.protocol import batch as batch_module
from wmps_acq.protocol import datagram as datagram_module
from wmps_acq.protocol.decode import FrameCheck, check_frame
from wmps_acq.protocol.messages import MAX_FRAME, SYNC

PROPERTY = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])


@dataclass(frozen=True)
class Piece:
    data: bytes
    intact: bool


def _payload_for(msg_type: int) -> st.SearchStrategy[bytes]:
    size = {0x01: 10, 0x10: 30, 0x20: 16}.get(msg_type, 0)
    return st.one_of(
        st.binary(min_size=size, max_size=size + 6),
        st.binary(min_size=0, max_size=max(size - 1, 0)),  # short (or empty for unknown)
        st.just(bytes(range(256)) * 4),  # exactly the maximum length
    )


@st.composite
def frames(draw: st.DrawFn) -> bytes:
    msg_type = draw(st.sampled_from([0x01, 0x10, 0x10, 0x10, 0x20, 0x00, 0x7F, 0xFF]))
    payload = draw(_payload_for(msg_type))
    return encode_frame(msg_type, payload, draw(st.integers(0, 0xFFFF)))


@st.composite
def pieces(draw: st.DrawFn) -> Piece:
    kind = draw(st.sampled_from(["frame", "frame", "frame", "junk", "flip", "cut"]))
    if kind == "junk":
        alphabet = st.sampled_from([0xA5, 0x5A, 0x01, 0x00, 0x04, 0xFF, 0x10])
        junk = draw(st.one_of(st.binary(max_size=40), st.lists(alphabet, max_size=12).map(bytes)))
        return Piece(junk, False)
    frame = draw(frames())
    if kind == "frame":
        return Piece(frame, True)
    if kind == "flip":
        bit = draw(st.integers(0, 8 * len(frame) - 1))
        flipped = bytearray(frame)
        flipped[bit // 8] ^= 1 << (bit % 8)
        return Piece(bytes(flipped), False)
    return Piece(frame[: draw(st.integers(0, len(frame) - 1))], False)


def no_accidental_frame(pieces_: list[Piece], data: bytes) -> bool:
    """False when junk happens to hold a CRC-valid frame (a 2^-16 coincidence, not a bug)."""
    starts: set[int] = set()
    offset = 0
    for p in pieces_:
        if p.intact:
            starts.add(offset)
        offset += len(p.data)
    pos = data.find(SYNC)
    while pos >= 0:
        if pos not in starts and len(data) - pos >= 10 and data[pos + 2] == 1:
            length = int.from_bytes(data[pos + 4 : pos + 6], "little")
            end = pos + 8 + length
            if length <= 1024 and end + 2 <= len(data):
                crc = int.from_bytes(data[end : end + 2], "little")
                if binascii.crc_hqx(data[pos + 2 : end], 0xFFFF) == crc:
                    return False
        pos = data.find(SYNC, pos + 1)
    return True


#: After the stream, enough junk to settle any frame the decoder still waits for.
FLUSH = b"\x00" * MAX_FRAME


def feed_all(framer: StreamFramer, chunks: list[bytes | bytearray | memoryview]) -> list[bytes]:
    out: list[bytes] = []
    for chunk in chunks:
        out += framer.feed(chunk)
        assert framer.buffered <= MAX_BUFFER
    return out


def split(data: bytes, cuts: list[int]) -> list[bytes]:
    points = sorted({min(c, len(data)) for c in cuts})
    bounds = [0, *points, len(data)]
    return [data[a:b] for a, b in itertools.pairwise(bounds)]


def scalar_path(chunks: list[bytes]) -> tuple[list[Message], StreamFramer, FrameAccounting]:
    """The reference: `StreamFramer` + `FrameAccounting`, frame by frame (input name "in")."""
    framer, accounting = StreamFramer(), FrameAccounting()
    messages: list[Message] = []
    for chunk in chunks:
        for frame in framer.feed(chunk):
            message = accounting.decode(frame, "in", framer.stats)
            if message is not None:
                messages.append(message)
    return messages, framer, accounting


stream_pieces = st.lists(pieces(), max_size=25)


@PROPERTY
@given(stream_pieces, st.lists(st.integers(0, 4000), max_size=8))
def test_every_intact_frame_exactly_once_in_order(pieces_: list[Piece], cuts: list[int]) -> None:
    data = b"".join(p.data for p in pieces_)
    assume(no_accidental_frame(pieces_, data + FLUSH))
    framer = StreamFramer()
    got = feed_all(framer, [*split(data, cuts), FLUSH])
    assert got == [p.data for p in pieces_ if p.intact]
    stats = framer.stats
    assert stats.bytes_in == sum(map(len, got)) + stats.bytes_skipped + framer.buffered
    assert stats.frames_ok == len(got)


@PROPERTY
@given(stream_pieces, st.lists(st.integers(0, 4000), max_size=8))
def test_a_stream_that_ends_gives_every_intact_frame(pieces_: list[Piece], cuts: list[int]) -> None:
    """At a link break no more bytes come: what was fed must already have given what
    waiting would have (the junk-settled stream above), with no byte left unaccounted."""
    data = b"".join(p.data for p in pieces_)
    assume(no_accidental_frame(pieces_, data))
    framer = StreamFramer()
    got = feed_all(framer, [*split(data, cuts)])
    held = framer.buffered
    framer.end()
    assert got == [p.data for p in pieces_ if p.intact]
    assert framer.buffered == 0
    stats = framer.stats
    assert stats.bytes_in == sum(map(len, got)) + stats.bytes_skipped
    assert stats.truncated >= (held > 0)


@PROPERTY
@given(stream_pieces, st.lists(st.integers(0, 4000), max_size=8))
def test_any_split_and_buffer_type_gives_identical_results(
    pieces_: list[Piece], cuts: list[int]
) -> None:
    data = b"".join(p.data for p in pieces_)
    ways: list[list[bytes | bytearray | memoryview]] = [
        [data],
        [data[: len(data) // 2], data[len(data) // 2 :]],
        [data[i : i + 1] for i in range(len(data))],
        list(split(data, cuts)),
        [bytearray(c) for c in split(data, cuts)],
        [memoryview(c) for c in split(data, cuts)],
    ]
    results = []
    for chunks in ways:
        framer = StreamFramer()
        results.append((feed_all(framer, chunks), framer.stats, framer.buffered))
    assert all(r == results[0] for r in results[1:])


@PROPERTY
@given(st.binary(max_size=3000), st.lists(st.integers(0, 3000), max_size=6))
def test_arbitrary_bytes_never_raise_and_stay_bounded(data: bytes, cuts: list[int]) -> None:
    framer = StreamFramer()
    feed_all(framer, list(split(data, cuts)))
    decoder = BatchDecoder("x")
    for chunk in split(data, cuts):
        decoder.feed(chunk)
        assert decoder.buffered <= MAX_BUFFER


def test_garbage_flood_keeps_the_buffer_bounded() -> None:
    framer = StreamFramer()
    # a valid header claiming 1024 bytes, repeated: the worst case for waiting
    claim = encode_frame(0x10, bytes(1024), 0)[:8]
    for _ in range(500):
        framer.feed(claim * 3)
        assert framer.buffered <= MAX_BUFFER
    assert framer.stats.crc_errors > 0


#: Line noise that passes for a header: sync, version 1, SWEEP, 1024 bytes claimed.
NOISE_HEADER = bytes.fromhex("a55a011000040000")


def test_a_whole_frame_after_a_noise_header_is_not_held_back() -> None:
    """On a serial line a frame's bytes come back to back, so a header with a whole valid
    frame inside the span it claims was none: the frame behind it comes out at once,
    not once 1 KiB more has arrived (39 s of heartbeats on a quiet link)."""
    sweep = encode_message(Sweep(3, 1, 2, 0, 1000, 5, 6, 7, 3, 9), 0)
    framer = StreamFramer()
    assert framer.feed(b"\x00\x11" + NOISE_HEADER) == []  # a header: it may be a frame
    assert framer.feed(sweep[:20]) == []  # and may still be: nothing whole inside it yet
    assert framer.feed(sweep[20:]) == [sweep]
    assert framer.buffered == 0
    assert framer.stats.crc_errors == 1  # the noise, as the CRC error it would be
    assert framer.stats.bytes_skipped == 2 + len(NOISE_HEADER)


@PROPERTY
@given(stream_pieces, st.lists(st.integers(0, 4000), max_size=8))
def test_nothing_whole_is_ever_held_behind_an_incomplete_frame(
    pieces_: list[Piece], cuts: list[int]
) -> None:
    """What the framer holds back after any feed never contains a whole valid frame past
    its first byte: a frame is held only for lack of bytes, never for a false header."""
    data = b"".join(p.data for p in pieces_)
    framer = StreamFramer()
    fed = 0
    for chunk in split(data, cuts):
        framer.feed(chunk)
        fed += len(chunk)
        held = data[fed - framer.buffered : fed]
        for start in range(1, len(held)):
            assert check_frame(held, start)[0] is not FrameCheck.OK


@pytest.mark.parametrize("length", [0, 1024])
def test_extreme_lengths_split_everywhere(length: int) -> None:
    frame = encode_frame(0x10, (bytes(range(256)) * 4)[:length], 65535)
    for cut in range(len(frame) + 1):
        framer = StreamFramer()
        assert framer.feed(frame[:cut]) + framer.feed(frame[cut:]) == [frame]


@PROPERTY
@given(stream_pieces, st.lists(st.integers(0, 4000), max_size=6), st.sampled_from([64, 1 << 20]))
def test_batch_decoder_equals_scalar_path(
    pieces_: list[Piece], cuts: list[int], chunk_bytes: int
) -> None:
    data = b"".join(p.data for p in pieces_) + FLUSH
    chunks = split(data, cuts)
    scalar, framer, accounting = scalar_path(chunks)
    decoder = BatchDecoder("in")
    original = batch_module.CHUNK_BYTES
    batch_module.CHUNK_BYTES = chunk_bytes  # exercise the internal chunking too
    try:
        results = [decoder.feed(chunk) for chunk in chunks]
    finally:
        batch_module.CHUNK_BYTES = original
    assert [m for r in results for m in r.messages()] == scalar
    assert [f for r in results for f in r.frames()] == feed_all(StreamFramer(), list(chunks))
    assert decoder.stats == framer.stats
    assert decoder.accounting.as_dict() == accounting.as_dict()


datagram_lists = st.lists(st.lists(pieces(), max_size=5), max_size=8)


@PROPERTY
@given(datagram_lists)
def test_datagram_keeps_frames_before_the_first_bad_one(groups: list[list[Piece]]) -> None:
    for group in groups:
        datagram = b"".join(p.data for p in group)
        # a cut frame completed by the next piece's first bytes (its CRC's last byte is
        # 0xA5) is a frame, not a bad piece: the coincidence the stream test sets aside too
        assume(no_accidental_frame(group, datagram))
        expected: list[bytes] = []
        for p in group:
            if p.intact:
                expected.append(p.data)
            elif p.data:  # (an empty bad piece is no piece at all)
                break
        stats = InputStats()
        assert frame_datagram(datagram, stats) == expected
        assert stats.frames_ok == len(expected)
        assert stats.bytes_skipped == len(datagram) - sum(map(len, expected))


@PROPERTY
@given(datagram_lists)
def test_datagram_batch_equals_one_by_one(groups: list[list[Piece]]) -> None:
    datagrams = [b"".join(p.data for p in g) for g in groups]
    one_acc, one_stats = FrameAccounting(), InputStats()
    one = [decode_datagrams([d], "peer", one_acc, one_stats) for d in datagrams]
    all_acc, all_stats = FrameAccounting(), InputStats()
    with patch.object(datagram_module, "BATCH_MIN_BYTES", 0):  # the batch path at any size
        together = decode_datagrams(datagrams, "peer", all_acc, all_stats)
    assert together == [r[0] for r in one]
    assert all_stats == one_stats
    assert all_acc.as_dict() == one_acc.as_dict()


def test_clean_datagrams_take_the_vectorised_path() -> None:
    datagrams = [encode_frame(0x10, bytes(30), s) * 2 for s in range(1000)]
    assert sum(map(len, datagrams)) >= datagram_module.BATCH_MIN_BYTES
    stats = InputStats()
    with patch.object(datagram_module, "decode_each", side_effect=AssertionError):
        out = decode_datagrams(datagrams, "p", FrameAccounting(), stats)
    assert [len(f) for f, _ in out] == [2] * 1000
    assert (stats.datagrams, stats.frames_ok, stats.bytes_skipped) == (1000, 2000, 0)


@st.composite
def sequenced_datagrams(draw: st.DrawFn) -> list[bytes]:
    """Datagrams as processors send them: mostly in-order SWEEPs of one processor, with
    gaps, duplicates, reordering, wraps, other types, short, long and damaged frames."""
    n_proc = draw(st.integers(1, 3))
    # processors often count alike: a frame of another one must not pass for the next in order
    seqs = [draw(st.sampled_from([0, 1, 2, 0xFFFE, 0xFFFF])) for _ in range(n_proc)]
    datagrams: list[bytes] = []
    for _ in range(draw(st.integers(1, 6))):
        parts: list[bytes] = []
        p = draw(st.integers(0, n_proc - 1))
        for _ in range(draw(st.integers(0, 9))):
            if draw(st.integers(0, 5)) == 0:
                p = draw(st.integers(0, n_proc - 1))
            step = draw(st.sampled_from([1] * 8 + [0, 2, 7, -1, -3, 2000, 40000]))
            seqs[p] = seq = (seqs[p] + step) & 0xFFFF
            kind = draw(st.sampled_from(["sweep"] * 8 + ["hello", "hb", "odd", "long", "bad"]))
            sweep = Sweep(p, 1, 2, seq, seq * 10, 5, 6, 7, 3, 9)
            if kind == "hello":
                frame = encode_message(Hello(p, 1, 1000, 4), seq)
            elif kind == "hb":
                frame = encode_message(Heartbeat(p, seq, 0, 0), seq)
            elif kind == "odd":  # an unknown type, or a SWEEP too short for its fields
                frame = encode_frame(draw(st.sampled_from([0x7F, 0x10])), bytes([p, 0]), seq)
            elif kind == "long":  # a longer SWEEP payload is decoded from its prefix
                frame = encode_frame(0x10, encode_message(sweep, seq)[8:-2] + b"xy", seq)
            else:
                frame = encode_message(sweep, seq)
                if kind == "bad":
                    frame = frame[: draw(st.integers(0, len(frame) - 1))] + b"\x00" * 40
            parts.append(frame)
        datagrams.append(b"".join(parts))
    return datagrams


#: Another processor's frame whose seq follows the previous frame's: not an in-order run.
_TWO_ALIKE = [
    encode_message(Sweep(0, 1, 2, 3, 4, 5, 6, 7, 3, 9), 1)
    + encode_message(Sweep(1, 1, 2, 3, 4, 5, 6, 7, 3, 9), 2)
]


@PROPERTY
@given(
    sequenced_datagrams(),
    st.sampled_from([0, 4, 1024]),
    st.sampled_from([1, 2, 256]),
    st.integers(0, 6),
)
@example(_TWO_ALIKE, 1024, 256, 1)
def test_fused_datagram_path_equals_general_path(
    datagrams: list[bytes], window: int, max_processors: int, split: int
) -> None:
    """`decode_each`'s fused SWEEP path against `frame_datagram` + `FrameAccounting.decode`
    (the per-datagram rule and accounting it replaces for valid SWEEPs), over several calls."""
    fused_acc, fused_stats = FrameAccounting(window, max_processors), InputStats()
    ref_acc, ref_stats = FrameAccounting(window, max_processors), InputStats()
    for batch in (datagrams[:split], datagrams[split:]):
        expected: list[tuple[list[bytes], list[Message]]] = []
        for datagram in batch:
            frames = frame_datagram(datagram, ref_stats)
            decoded = [ref_acc.decode(f, "peer", ref_stats) for f in frames]
            expected.append((frames, [m for m in decoded if m is not None]))
        buffers = [memoryview(d) if i % 2 else d for i, d in enumerate(batch)]
        got = datagram_module.decode_each(buffers, "peer", fused_acc, fused_stats)
        assert got == expected
        assert all(type(f) is bytes for frames, _ in got for f in frames)
        assert [type(m) for _, ms in got for m in ms] == [type(m) for _, ms in expected for m in ms]
    assert fused_stats == ref_stats
    assert fused_acc.as_dict() == ref_acc.as_dict()
    assert fused_acc.untracked_frames == ref_acc.untracked_frames
    for pid, proc in ref_acc.processors.items():  # the state later frames are judged by
        assert fused_acc.processors[pid].sequence._missing == proc.sequence._missing
