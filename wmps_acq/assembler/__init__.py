"""Frame assembler: sweeps -> per-object measurement cycles (pure logic, injected clock)."""

from wmps_acq.assembler.frame_assembler import SWEEP_FIELDS, FrameAssembler
from wmps_acq.assembler.model import (
    AssemblerConfig,
    AssemblerStats,
    ClockSyncState,
    CycleFrame,
    HostClockState,
    ReceiverId,
)

__all__ = [
    "SWEEP_FIELDS",
    "AssemblerConfig",
    "AssemblerStats",
    "ClockSyncState",
    "CycleFrame",
    "FrameAssembler",
    "HostClockState",
    "ReceiverId",
]
