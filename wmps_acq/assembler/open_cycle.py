"""One open measurement cycle: the sweeps it holds, and its conversion to a `CycleFrame`.

Sweeps are kept as plain tuples while the cycle is open (an append per sweep)
and turned into the frame's arrays once, vectorised, when it is released.
"""

from __future__ import annotations

import struct
from itertools import chain

import numpy as np

from wmps_acq.assembler.model import CycleFrame, ReceiverId

#: Row layout of one accepted sweep inside an open cycle (converted to arrays on close).
#: (receiver, transmitter, t_sync_s, dt1_ticks, dt2_ticks, s_per_tick, period_s, flags, quality)
Row = tuple[int, int, float, int, int, float, float, int, int]
ROW_FIELDS = 9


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
        # Packing the rows as doubles and viewing the bytes gives the array np.array(rows)
        # would, at about two thirds of its cost (it converts element by element).
        rows = self.rows
        packed = struct.pack(f"{ROW_FIELDS * len(rows)}d", *chain.from_iterable(rows))
        a = np.frombuffer(packed, dtype=np.float64).reshape(-1, ROW_FIELDS)
        a = a[np.lexsort((a[:, 2], a[:, 1], a[:, 0]))]
        receiver = a[:, 0].astype(np.int64)
        transmitter = a[:, 1].astype(np.int64)
        flags = a[:, 7].astype(np.int64)
        period = a[:, 6]
        dt1 = a[:, 3] * a[:, 5]
        dt2 = a[:, 4] * a[:, 5]
        known = period > 0.0
        bit1 = (flags & 1) != 0
        bit2 = (flags & 2) != 0
        invalid1 = bit1 & known & (dt1 >= period)
        invalid2 = bit2 & known & (dt2 >= period)
        valid1 = bit1 & ~invalid1
        valid2 = bit2 & ~invalid2
        n_invalid = int(np.count_nonzero(invalid1)) + int(np.count_nonzero(invalid2))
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
            t_sync_s=a[:, 2].copy(),
            dt1_s=dt1,
            dt2_s=dt2,
            period_s=period.copy(),
            valid1=valid1,
            valid2=valid2,
            weak=(flags & 4) != 0,
            quality=a[:, 8].astype(np.uint8),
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
