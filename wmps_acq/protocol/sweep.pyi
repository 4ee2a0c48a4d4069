"""Type stub of the compiled SWEEP message (`sweep.pyx`): a dataclass to its callers."""

from dataclasses import dataclass
from struct import Struct
from typing import ClassVar

from wmps_acq.protocol.codes import MessageType

@dataclass
class Sweep:
    processor_id: int
    channel: int
    transmitter_id: int
    revolution: int
    t_sync: int
    dt1: int
    dt2: int
    period: int
    flags: int
    quality: int = 0

    TYPE: ClassVar[MessageType]
    LAYOUT: ClassVar[Struct]

    @property
    def dt1_valid(self) -> bool: ...
    @property
    def dt2_valid(self) -> bool: ...
    @property
    def weak(self) -> bool: ...
