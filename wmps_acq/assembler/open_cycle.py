"""One open measurement cycle: the sweeps it holds, and its conversion to a `CycleFrame`.

Sweeps are kept as plain tuples while the cycle is open (an append per sweep)
and turned into the frame's arrays once, in one compiled loop, when it is
released (`_frame_kernel.frame_arrays`).
"""

from __future__ import annotations

import numpy as np

from wmps_acq.assembler._frame_kernel import frame_arrays
from wmps_acq.assembler.model import CycleFrame, ReceiverId

#: Row layout of one accepted sweep inside an open cycle (converted to arrays on close).
#: (receiver, transmitter, t_sync_s, dt1_ticks, dt2_ticks, s_per_tick, period_s, flags, quality,
#: the transmitter's measured relative period change RMS, 0 while unknown)
Row = tuple[int, int, float, int, int, float, float, int, int, float]
class OpenCycle:
    """State of one cycle until it is released (times: reference s; host: host s)."""

    __slots__ = (
        "closed",
        "complete",
        "deadline",
        "expected",
        "hits",
        "host_closed",
        "host_first",
        "index",
        "keys",
        "n_expected",
        "ref",
        "rows",
        "t_end",
        "t_start",
    )

    def __init__(self, index: int, ref: int, t_start: float, t_end: float, host: float) -> None:
        self.index = index
        self.ref = ref
        self.t_start = t_start
        self.t_end = t_end
        self.host_first = host
        self.host_closed = host
        self.deadline = host
        self.rows: list[Row] = []
        self.keys: set[int] = set()
        self.expected: frozenset[int] = frozenset()
        self.n_expected = 0
        self.hits = 0
        self.closed = False
        self.complete = False

    def to_frame(
        self, name: str, kind: str, receivers: tuple[ReceiverId, ...], reference_processor: int
    ) -> tuple[CycleFrame, frozenset[int], int]:
        """(the frame, the (receiver << 8 | transmitter) pairs it holds, planes made invalid).

        Rows are sorted by (receiver, transmitter, t_sync); a plane whose delay is a full
        period or more is marked invalid (spec 1).
        """
        n = len(self.rows)
        receiver, transmitter = np.empty((2, n), dtype=np.int64)
        t_sync, dt1, dt2, period, change = np.empty((5, n))
        valid1, valid2, weak = np.empty((3, n), dtype=np.bool_)
        quality = np.empty(n, dtype=np.uint8)
        n_invalid = frame_arrays(
            self.rows, receiver, transmitter, t_sync, dt1, dt2, period, valid1.view(np.uint8),
            valid2.view(np.uint8), weak.view(np.uint8), quality, change,
        )  # fmt: skip
        seen = frozenset((receiver * 256 + transmitter).tolist())
        missing = tuple(sorted((rt >> 8, rt & 255) for rt in self.expected - seen))
        frame = CycleFrame(
            object=name,
            index=self.index,
            reference_transmitter=self.ref,
            t_start_s=self.t_start,
            t_end_s=self.t_end,
            receiver=receiver,
            transmitter=transmitter,
            t_sync_s=t_sync,
            dt1_s=dt1,
            dt2_s=dt2,
            period_s=period,
            valid1=valid1,
            valid2=valid2,
            weak=weak,
            quality=quality,
            period_change_rms=change,
            complete=self.complete,
            n_expected=self.n_expected,
            missing=missing,
            kind=kind,
            receivers=receivers,
            reference_processor=reference_processor,
            host_first_s=self.host_first,
            host_closed_s=self.host_closed,
        )
        return frame, seen, n_invalid
