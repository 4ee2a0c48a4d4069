"""Scalar WSP/1 decoding: the spec's worked example, round trips, header rejections."""

from __future__ import annotations

import binascii
import math
import struct

import pytest

from wmps_acq.protocol import (
    FrameCheck,
    Heartbeat,
    Hello,
    Message,
    PayloadError,
    Sweep,
    check_frame,
    decode_frame,
    decode_payload,
    encode_frame,
    encode_message,
)

#: Spec section 4, copied from the page (not produced by our encoder).
WORKED_EXAMPLE = bytes.fromhex(
    "a55a01101e000000010003020700000040420f000000000020a10700d012130080841e0003c833ab"
)


def test_worked_example_decodes_to_its_fields() -> None:
    message = decode_frame(WORKED_EXAMPLE)
    assert message == Sweep(
        processor_id=1,
        channel=3,
        transmitter_id=2,
        revolution=7,
        t_sync=1_000_000,
        dt1=500_000,
        dt2=1_250_000,
        period=2_000_000,
        flags=0x03,
        quality=200,
    )
    assert isinstance(message, Sweep)
    assert message.dt1_valid
    assert message.dt2_valid
    assert not message.weak
    assert math.degrees(2 * math.pi * message.dt1 / message.period) == pytest.approx(90.0)
    assert math.degrees(2 * math.pi * message.dt2 / message.period) == pytest.approx(225.0)


def test_worked_example_crc_is_the_spec_value() -> None:
    assert binascii.crc_hqx(WORKED_EXAMPLE[2:38], 0xFFFF) == 0xAB33
    assert check_frame(WORKED_EXAMPLE) == (FrameCheck.OK, 40)


MESSAGES: list[Message] = [
    Hello(processor_id=7, firmware=0x0102, tick_hz=100_000_000, channels=12, flags=0),
    Sweep(0xFFFF, 255, 255, 0xFFFFFFFF, 2**64 - 1, 0xFFFFFFFF, 1, 0, 0xFF, 255),
    Heartbeat(processor_id=3, ticks=2**40 + 5, status=0x0003, dropped=99),
]


@pytest.mark.parametrize("message", MESSAGES, ids=lambda m: type(m).__name__)
@pytest.mark.parametrize("seq", [0, 1, 65535])
def test_encode_decode_round_trip(message: Message, seq: int) -> None:
    frame = encode_message(message, seq)
    assert decode_frame(frame) == message
    assert encode_message(decode_frame(frame), seq) == frame  # type: ignore[arg-type]


def test_longer_payload_is_decoded_from_its_prefix() -> None:
    payload = Hello.LAYOUT.pack(5, 1, 1000, 4, 0) + b"future fields"
    assert decode_frame(encode_frame(0x01, payload, 9)) == Hello(5, 1, 1000, 4, 0)


@pytest.mark.parametrize(("msg_type", "size"), [(0x01, 10), (0x10, 30), (0x20, 16)])
def test_short_payload_is_reported(msg_type: int, size: int) -> None:
    assert decode_payload(msg_type, bytes(size - 1)) is PayloadError.SHORT_PAYLOAD
    assert not isinstance(decode_payload(msg_type, bytes(size)), PayloadError)


def test_unknown_type_is_reported_not_raised() -> None:
    assert decode_frame(encode_frame(0x7E, b"abc", 1)) is PayloadError.UNKNOWN_TYPE


@pytest.mark.parametrize("length", [0, 1, 1024])
def test_lengths_up_to_the_maximum_are_frames(length: int) -> None:
    frame = encode_frame(0x55, (bytes(range(256)) * 4)[:length], 0)
    assert check_frame(frame) == (FrameCheck.OK, 10 + length)


@pytest.mark.parametrize("length", [1025, 65535])
def test_length_over_the_maximum_is_rejected_from_the_header(length: int) -> None:
    header = struct.pack("<2sBBHH", b"\xa5\x5a", 1, 0x10, length, 0)
    assert check_frame(header) == (FrameCheck.BAD_LENGTH, 0)
    # as soon as the length field is in, before the sequence number after it
    assert check_frame(header[:6]) == (FrameCheck.BAD_LENGTH, 0)


def test_header_rejections_in_arrival_order() -> None:
    good = encode_message(MESSAGES[0], 4)
    assert check_frame(good[:1]) == (FrameCheck.NEED_MORE, 0)
    assert check_frame(b"\x00") == (FrameCheck.NO_SYNC, 0)  # one byte is enough to tell
    assert check_frame(good[:2]) == (FrameCheck.NEED_MORE, 0)
    assert check_frame(b"\xa5\x5a\x02") == (FrameCheck.BAD_VERSION, 0)
    assert check_frame(good[:5]) == (FrameCheck.NEED_MORE, 0)
    assert check_frame(good[:-1]) == (FrameCheck.NEED_MORE, 0)
    assert check_frame(b"\x00" + good) == (FrameCheck.NO_SYNC, 0)
    assert check_frame(b"\xa5\x00") == (FrameCheck.NO_SYNC, 0)
    corrupted = bytearray(good)
    corrupted[12] ^= 0x01
    assert check_frame(corrupted) == (FrameCheck.BAD_CRC, 0)
    assert decode_frame(good + b"\x00") is FrameCheck.BAD_LENGTH  # not exactly one frame
