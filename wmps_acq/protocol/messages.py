"""Typed WSP/1 messages and their fixed payload layouts (spec sections 2 and 3).

The `struct` formats here (SWEEP's in `sweep.pyx`) are the single definition of
each layout; the encoder, the scalar decoder and the numpy batch decoder all
derive from them.

HELLO and HEARTBEAT are plain slotted dataclasses. SWEEP, built for every decoded
frame (~100,000 per second on a large cell), is compiled (`sweep.pyx`): a
dataclass to its callers, with the wire's C integers as fields. None is frozen (a
frozen dataclass costs ten times more to construct); treat them as values all
the same: nothing in the pipeline mutates one.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

# re-exported: the messages' module is where callers find every message type and code
from wmps_acq.protocol.codes import HeartbeatStatus as HeartbeatStatus
from wmps_acq.protocol.codes import MessageType as MessageType
from wmps_acq.protocol.codes import SweepFlags as SweepFlags
from wmps_acq.protocol.sweep import Sweep as Sweep

SYNC = b"\xa5\x5a"
VERSION = 0x01
#: sync(2) version(1) type(1) length(2) seq(2)
HEADER = struct.Struct("<2sBBHH")
HEADER_SIZE = HEADER.size
CRC_SIZE = 2
#: Largest payload the spec allows; a bigger length field is corruption.
MAX_PAYLOAD = 1024
MAX_FRAME = HEADER_SIZE + MAX_PAYLOAD + CRC_SIZE


@dataclass(slots=True)
class Hello:
    """0x01 HELLO: processor identity."""

    processor_id: int
    firmware: int
    tick_hz: int
    channels: int
    flags: int = 0

    TYPE = MessageType.HELLO
    LAYOUT = struct.Struct("<HHIBB")


@dataclass(slots=True)
class Heartbeat:
    """0x20 HEARTBEAT: processor health."""

    processor_id: int
    ticks: int
    status: int
    dropped: int

    TYPE = MessageType.HEARTBEAT
    LAYOUT = struct.Struct("<HQHI")

    @property
    def clock_unlocked(self) -> bool:
        return bool(self.status & HeartbeatStatus.CLOCK_UNLOCKED)


Message = Hello | Sweep | Heartbeat

#: Message classes by wire type, for the decoders.
MESSAGE_CLASSES: dict[int, type[Hello] | type[Sweep] | type[Heartbeat]] = {
    cls.TYPE: cls for cls in (Hello, Sweep, Heartbeat)
}
