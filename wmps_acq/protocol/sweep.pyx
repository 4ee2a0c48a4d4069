# cython: language_level=3
"""The SWEEP message, compiled: a dataclass whose fields are the wire's own C integers.

A SWEEP is built for every decoded frame (~100,000 per second on a large cell) and
read field by field by the frame assembler. As a slotted Python dataclass its
construction ran its generated ``__init__`` in the interpreter and made a Python
int of each wide field, and each of the assembler's ten reads went through the
attribute machinery. As a Cython dataclass (`cython.dataclasses`) the decoder
fills its C fields directly and the assembler reads them as C values (both
``cimport`` its layout, ``sweep.pxd``), while to Python it is still a dataclass:
``dataclasses.fields``/``replace``/``astuple``, keyword construction, equality,
repr and pickling behave as before.

The fields have the widths of the wire's layout (``Sweep.LAYOUT``), so a SWEEP
the wire cannot carry cannot be built: a negative value or one too wide for its
field raises OverflowError, and a value that is not an integer (a float, NaN)
TypeError, at construction, where a caller sees it, instead of reaching the
assembler. Treat a SWEEP as a value: nothing in the pipeline mutates one.
"""

import struct

cimport cython
from cpython.number cimport PyNumber_Index
from cython.dataclasses cimport dataclass

from wmps_acq.protocol.codes import MessageType, SweepFlags

cdef unsigned char DT1_VALID = SweepFlags.DT1_VALID
cdef unsigned char DT2_VALID = SweepFlags.DT2_VALID
cdef unsigned char WEAK = SweepFlags.WEAK


@dataclass(init=False)
cdef class Sweep:
    """0x10 SWEEP: one transmitter revolution seen by one receiver channel."""

    processor_id: cython.ushort
    channel: cython.uchar
    transmitter_id: cython.uchar
    revolution: cython.uint
    t_sync: cython.ulonglong
    dt1: cython.uint
    dt2: cython.uint
    period: cython.uint
    flags: cython.uchar
    quality: cython.uchar = 0

    TYPE = MessageType.SWEEP
    LAYOUT = struct.Struct("<HBBIQIIIBB")

    def __init__(
        self, processor_id, channel, transmitter_id, revolution, t_sync, dt1, dt2, period,
        flags, quality=0,
    ):  # fmt: skip
        # Each value as an integer (`operator.index`: an int, a numpy integer), then into
        # its C field (OverflowError out of its range). A C field alone would take a float
        # and drop its fraction (1.5 ticks -> 1) without a word.
        self.processor_id = PyNumber_Index(processor_id)
        self.channel = PyNumber_Index(channel)
        self.transmitter_id = PyNumber_Index(transmitter_id)
        self.revolution = PyNumber_Index(revolution)
        self.t_sync = PyNumber_Index(t_sync)
        self.dt1 = PyNumber_Index(dt1)
        self.dt2 = PyNumber_Index(dt2)
        self.period = PyNumber_Index(period)
        self.flags = PyNumber_Index(flags)
        self.quality = PyNumber_Index(quality)

    @property
    def dt1_valid(self):
        return bool(self.flags & DT1_VALID)

    @property
    def dt2_valid(self):
        return bool(self.flags & DT2_VALID)

    @property
    def weak(self):
        return bool(self.flags & WEAK)
