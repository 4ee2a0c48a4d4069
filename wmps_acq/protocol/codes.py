"""WSP/1 type codes and flag bits (spec section 3), apart from the messages that use them.

A module of its own so that the compiled `Sweep` (`sweep.pyx`) and the pure-Python
messages (`messages`) take them from one place without importing each other.
"""

from __future__ import annotations

from enum import IntEnum, IntFlag


class MessageType(IntEnum):
    """WSP/1 message types (spec section 3)."""

    HELLO = 0x01
    SWEEP = 0x10
    HEARTBEAT = 0x20


class SweepFlags(IntFlag):
    """Bits of SWEEP ``flags``; bits 3-7 are reserved and ignored."""

    DT1_VALID = 0x01
    DT2_VALID = 0x02
    WEAK = 0x04


class HeartbeatStatus(IntFlag):
    """Bits of HEARTBEAT ``status``."""

    CLOCK_UNLOCKED = 0x01
    BUFFER_OVERFLOW = 0x02
