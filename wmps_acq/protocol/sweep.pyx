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
field raises OverflowError at construction, where a caller sees it, instead of
reaching the assembler. Treat a SWEEP as a value: nothing in the pipeline
mutates one.
"""

import struct

cimport cython
from cython.dataclasses cimport dataclass

from wmps_acq.protocol.codes import MessageType, SweepFlags

cdef unsigned char DT1_VALID = SweepFlags.DT1_VALID
cdef unsigned char DT2_VALID = SweepFlags.DT2_VALID
cdef unsigned char WEAK = SweepFlags.WEAK


@dataclass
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

    @property
    def dt1_valid(self):
        return bool(self.flags & DT1_VALID)

    @property
    def dt2_valid(self):
        return bool(self.flags & DT2_VALID)

    @property
    def weak(self):
        return bool(self.flags & WEAK)
