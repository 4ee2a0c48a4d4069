"""Type stub of the compiled SWEEP message (`sweep.pyx`): a dataclass to its callers."""

from dataclasses import dataclass
from struct import Struct
from typing import ClassVar, SupportsIndex

from wmps_acq.protocol.codes import MessageType

@dataclass(init=False)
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

    def __init__(
        self,
        processor_id: SupportsIndex,
        channel: SupportsIndex,
        transmitter_id: SupportsIndex,
        revolution: SupportsIndex,
        t_sync: SupportsIndex,
        dt1: SupportsIndex,
        dt2: SupportsIndex,
        period: SupportsIndex,
        flags: SupportsIndex,
        quality: SupportsIndex = 0,
    ) -> None: ...

    @property
    def dt1_valid(self) -> bool: ...
    @property
    def dt2_valid(self) -> bool: ...
    @property
    def weak(self) -> bool: ...
