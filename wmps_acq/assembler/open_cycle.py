"""One open measurement cycle: the sweeps it holds, and its conversion to a `CycleFrame`.

Sweeps are kept as plain tuples while the cycle is open (an append per sweep)
and turned into the frame's arrays once, vectorised, when it is released.
"""

from __future__ import annotations

import struct
from itertools import starmap

import numpy as np
import numpy.typing as npt

from wmps_acq.assembler.model import CycleFrame, ReceiverId

#: Row layout of one accepted sweep inside an open cycle (converted to arrays on close).
#: (receiver, transmitter, t_sync_s, dt1_ticks, dt2_ticks, s_per_tick, period_s, flags, quality,
#: the transmitter's measured relative period change RMS, 0 while unknown)
Row = tuple[int, int, float, int, int, float, float, int, int, float]
_ROW_NAMES = (
    "receiver", "transmitter", "t", "dt1", "dt2", "scale", "period", "flags", "quality", "change",
)  # fmt: skip
#: `Row` packed as it is typed (int64 and double) and viewed as a record: ~2.5 times cheaper
#: than ``np.array(rows)``, which converts element by element.
_ROW = struct.Struct("<qqdqqddqqd")
_ROW_DTYPE = np.dtype(
    list(
        zip(
            _ROW_NAMES,
            ["<i8", "<i8", "<f8", "<i8", "<i8", "<f8", "<f8", "<i8", "<i8", "<f8"],
            strict=True,
        )
    )
)
#: The same record with every field a double: rows that do not fit `_ROW` (a hand-made
#: sweep with a float or an out-of-range int) convert as ``np.array(rows, float64)`` does.
_FLOAT_ROW_DTYPE = np.dtype([(n, "<f8") for n in _ROW_NAMES])


def _records(rows: list[Row]) -> npt.NDArray[np.void]:
    """The rows as a record array (fields named `_ROW_NAMES`)."""
    try:
        return np.frombuffer(b"".join(starmap(_ROW.pack, rows)), dtype=_ROW_DTYPE)
    except struct.error:
        floats = np.array(rows, dtype=np.float64).reshape(-1, len(_ROW_NAMES))
        return floats.view(_FLOAT_ROW_DTYPE).reshape(-1)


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
        a = _records(self.rows)
        a = a[np.lexsort((a["t"], a["transmitter"], a["receiver"]))]
        receiver = a["receiver"].astype(np.int64)
        transmitter = a["transmitter"].astype(np.int64)
        flags = a["flags"].astype(np.int64)
        period = a["period"].copy()
        dt1 = a["dt1"] * a["scale"]
        dt2 = a["dt2"] * a["scale"]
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
            t_sync_s=a["t"].copy(),
            dt1_s=dt1,
            dt2_s=dt2,
            period_s=period,
            valid1=valid1,
            valid2=valid2,
            weak=(flags & 4) != 0,
            quality=a["quality"].astype(np.uint8),
            period_change_rms=a["change"].copy(),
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
