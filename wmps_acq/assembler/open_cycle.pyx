# cython: language_level=3, boundscheck=False, wraparound=False, cdivision=True, initializedcheck=False
"""One open measurement cycle: the sweeps it holds, and its conversion to a `CycleFrame`.

Compiled (a `cdef class`, `open_cycle.pxd`): the cycle grid's compiled hot path
appends each accepted sweep as ten doubles to a C buffer and checks it for a
duplicate in a small open-addressing table of (t_sync, receiver << 8 | transmitter),
so no tuple, int or set entry is made per sweep. When the cycle is released the
buffer is sorted by (receiver, transmitter, t_sync) with qsort and turned into the
frame's arrays in one loop. Every field is held as a double, as the frame's arrays
take them, so a hand-made row with a float or a huge int converts as ``float(x)``
does.
"""

from cpython.buffer cimport PyBUF_WRITABLE, PyBuffer_Release, PyObject_GetBuffer
from libc.stdlib cimport free, malloc, qsort, realloc
from libc.string cimport memset

import numpy as np

from wmps_acq.assembler.model import CycleFrame

#: Row layout of one accepted sweep inside an open cycle (converted to arrays on close).
#: (receiver, transmitter, t_sync_s, dt1_ticks, dt2_ticks, s_per_tick, period_s, flags, quality,
#: the transmitter's relative period change RMS as `periods.RevolutionTracker` weighs it)
Row = tuple[int, int, float, int, int, float, float, int, int, float]

#: Rows a cycle's buffer starts with (doubled when full); key slots are kept at >= 2x rows.
cdef Py_ssize_t FIRST_ROWS = 64
#: The per-sweep completeness test compares with n_expected clipped to this.
cdef long long NEED_MAX = 1LL << 62


cdef struct Order:
    double receiver
    double transmitter
    double t
    Py_ssize_t row


cdef int _compare(const void* a, const void* b) noexcept nogil:
    """(receiver, transmitter, t), then the row's order (no two rows compare equal)."""
    cdef const Order* x = <const Order*> a
    cdef const Order* y = <const Order*> b
    if x.receiver != y.receiver:
        return -1 if x.receiver < y.receiver else 1
    if x.transmitter != y.transmitter:
        return -1 if x.transmitter < y.transmitter else 1
    if x.t != y.t:
        return -1 if x.t < y.t else 1
    return -1 if x.row < y.row else (1 if x.row > y.row else 0)


cdef inline Py_ssize_t _slot(unsigned long long t_sync, long long rt, Py_ssize_t mask) noexcept:
    """First probe of a key (a 64-bit mix of both parts: ticks of one cycle differ in few bits)."""
    cdef unsigned long long h = t_sync * 0x9E3779B97F4A7C15ULL ^ <unsigned long long> rt
    h ^= h >> 29
    h *= 0xBF58476D1CE4E5B9ULL
    h ^= h >> 32
    return <Py_ssize_t> (h & <unsigned long long> mask)


cdef class OpenCycle:
    """State of one cycle until it is released (times: reference s; host: host s)."""

    def __init__(self, index: int, ref: int, t_start: float, t_end: float, host: float) -> None:
        self.index = index
        self.ref = ref
        self.t_start = t_start
        self.t_end = t_end
        self.host_first = host
        self.host_closed = host
        self.deadline = host
        self.expected = frozenset()
        self.n_expected = 0
        self._need = 0
        self.hits = 0
        self.closed = False
        self.complete = False

    def __dealloc__(self) -> None:
        free(self._rows)
        free(self._keys)

    cdef void set_expected(self, frozenset expected, object n_expected) except *:
        """The pairs this cycle waits for and the sweeps it should hold (`n_expected`)."""
        self.expected = expected
        self.n_expected = n_expected
        if n_expected > NEED_MAX:
            self._need = NEED_MAX
        elif n_expected < -NEED_MAX:
            self._need = -NEED_MAX
        else:
            self._need = n_expected

    cdef bint add_key(self, unsigned long long t_sync, long long rt, bint insert) except -1:
        """False when (t_sync, rt) is there already (a duplicate sweep); else True, and
        remembered if `insert`."""
        cdef Py_ssize_t i, mask, old_slots = self._key_slots
        cdef Key* old = self._keys
        if 2 * (self.n_rows + 1) > self._key_slots:  # keep the table at most half full
            self._key_slots = 4 * FIRST_ROWS if old_slots == 0 else 2 * old_slots
            self._keys = <Key*> malloc(self._key_slots * sizeof(Key))
            if self._keys == NULL:
                self._keys, self._key_slots = old, old_slots
                raise MemoryError()
            memset(self._keys, 0, self._key_slots * sizeof(Key))
            for i in range(old_slots):
                if old[i].rt_plus_1:
                    self._insert(old[i].t_sync, old[i].rt_plus_1)
            free(old)
        mask = self._key_slots - 1
        i = _slot(t_sync, rt, mask)
        while self._keys[i].rt_plus_1:
            if self._keys[i].rt_plus_1 == rt + 1 and self._keys[i].t_sync == t_sync:
                return False
            i = (i + 1) & mask
        if insert:
            self._keys[i].t_sync = t_sync
            self._keys[i].rt_plus_1 = rt + 1
        return True

    cdef void _insert(self, unsigned long long t_sync, long long rt_plus_1) noexcept:
        cdef Py_ssize_t mask = self._key_slots - 1
        cdef Py_ssize_t i = _slot(t_sync, rt_plus_1 - 1, mask)
        while self._keys[i].rt_plus_1:
            i = (i + 1) & mask
        self._keys[i].t_sync = t_sync
        self._keys[i].rt_plus_1 = rt_plus_1

    cdef int append(
        self, double r, double tx, double t, double dt1, double dt2, double scale,
        double period_s, double flags, double quality, double change,
    ) except -1:
        """One accepted sweep's row (`Row`'s fields, in its order)."""
        cdef double* row
        cdef double* grown
        if self.n_rows == self._capacity:
            self._capacity = FIRST_ROWS if self._capacity == 0 else 2 * self._capacity
            grown = <double*> realloc(self._rows, self._capacity * FIELDS * sizeof(double))
            if grown == NULL:
                self._capacity = self.n_rows
                raise MemoryError()
            self._rows = grown
        row = self._rows + FIELDS * self.n_rows
        row[0] = r
        row[1] = tx
        row[2] = t
        row[3] = dt1
        row[4] = dt2
        row[5] = scale
        row[6] = period_s
        row[7] = flags
        row[8] = quality
        row[9] = change
        self.n_rows += 1
        return 0

    def set_rows(self, rows: list[tuple[object, ...]]) -> None:
        """Replace the rows by ``rows`` (`Row`'s fields, each taken as ``float(x)``, as the
        sweep path stores them): how a test hands `to_frame` rows of its own. The
        duplicate keys are not rebuilt: only `add_key` makes them."""
        cdef tuple row
        cdef list v
        self.n_rows = 0
        for row in rows:
            if len(row) != FIELDS:
                raise ValueError(f"a cycle row has {len(row)} fields, not {FIELDS}")
            v = [float(x) for x in row]
            self.append(v[0], v[1], v[2], v[3], v[4], v[5], v[6], v[7], v[8], v[9])

    def to_frame(
        self, str name, str kind, tuple receivers, long long reference_processor,
        host_clock: tuple[float, float] | None = None,
    ) -> tuple[CycleFrame, frozenset[int], int]:
        """(the frame, the (receiver << 8 | transmitter) pairs it holds, planes made invalid);
        ``host_clock``: the reference processor's mapping now (`CycleFrame.host_clock`).

        Rows are sorted by (receiver, transmitter, t_sync); a plane whose delay is a full
        period or more is marked invalid (spec 1).
        """
        cdef Py_ssize_t n = self.n_rows
        # One block per dtype (its rows are the frame's arrays), written through raw buffers:
        # typed memoryviews of eleven arrays cost more than the loop below.
        ints = np.empty((2, n), dtype=np.int64)
        floats = np.empty((5, n))
        bools = np.empty((3, n), dtype=np.bool_)
        quality_a = np.empty(n, dtype=np.uint8)
        cdef Py_buffer ints_buf, floats_buf, bools_buf, quality_buf
        PyObject_GetBuffer(ints, &ints_buf, PyBUF_WRITABLE)
        PyObject_GetBuffer(floats, &floats_buf, PyBUF_WRITABLE)
        PyObject_GetBuffer(bools, &bools_buf, PyBUF_WRITABLE)
        PyObject_GetBuffer(quality_a, &quality_buf, PyBUF_WRITABLE)
        cdef long long* receiver = <long long*> ints_buf.buf
        cdef long long* transmitter = receiver + n
        cdef double* t_sync_s = <double*> floats_buf.buf
        cdef double* dt1_s = t_sync_s + n
        cdef double* dt2_s = dt1_s + n
        cdef double* period_s = dt2_s + n
        cdef double* period_change_rms = period_s + n
        cdef unsigned char* valid1 = <unsigned char*> bools_buf.buf
        cdef unsigned char* valid2 = valid1 + n
        cdef unsigned char* weak = valid2 + n
        cdef unsigned char* quality = <unsigned char*> quality_buf.buf
        cdef int n_invalid = 0
        cdef Py_ssize_t i, k
        cdef long long flags, rt, last_rt = -1
        cdef double period
        cdef bint bit
        cdef double* values = self._rows
        cdef Order* order = <Order*> malloc(max(n, 1) * sizeof(Order))
        cdef list seen_rt = []
        try:
            if order == NULL:
                raise MemoryError()
            with nogil:
                for i in range(n):
                    order[i].receiver = values[FIELDS * i + 0]
                    order[i].transmitter = values[FIELDS * i + 1]
                    order[i].t = values[FIELDS * i + 2]
                    order[i].row = i
                qsort(order, n, sizeof(Order), _compare)
                for i in range(n):
                    k = order[i].row
                    receiver[i] = <long long> values[FIELDS * k + 0]
                    transmitter[i] = <long long> values[FIELDS * k + 1]
                    t_sync_s[i] = values[FIELDS * k + 2]
                    dt1_s[i] = values[FIELDS * k + 3] * values[FIELDS * k + 5]
                    dt2_s[i] = values[FIELDS * k + 4] * values[FIELDS * k + 5]
                    period = values[FIELDS * k + 6]
                    period_s[i] = period
                    flags = <long long> values[FIELDS * k + 7]
                    bit = (flags & 1) != 0
                    valid1[i] = bit and not (period > 0.0 and dt1_s[i] >= period)
                    n_invalid += bit and not valid1[i]
                    bit = (flags & 2) != 0
                    valid2[i] = bit and not (period > 0.0 and dt2_s[i] >= period)
                    n_invalid += bit and not valid2[i]
                    weak[i] = (flags & 4) != 0
                    quality[i] = <unsigned char> (<long long> values[FIELDS * k + 8])
                    period_change_rms[i] = values[FIELDS * k + 9]
            for i in range(n):  # sorted: a pair's rows are adjacent
                rt = receiver[i] * 256 + transmitter[i]
                if rt != last_rt:
                    seen_rt.append(rt)
                    last_rt = rt
        finally:
            free(order)
            PyBuffer_Release(&ints_buf)
            PyBuffer_Release(&floats_buf)
            PyBuffer_Release(&bools_buf)
            PyBuffer_Release(&quality_buf)
        receiver_a, transmitter_a = ints
        t_sync_a, dt1_a, dt2_a, period_a, change_a = floats
        valid1_a, valid2_a, weak_a = bools
        seen = frozenset(seen_rt)
        unseen = self.expected - seen
        missing = tuple(sorted([(rt >> 8, rt & 255) for rt in unseen])) if unseen else ()
        frame = CycleFrame(
            object=name,
            index=self.index,
            reference_transmitter=self.ref,
            t_start_s=self.t_start,
            t_end_s=self.t_end,
            receiver=receiver_a,
            transmitter=transmitter_a,
            t_sync_s=t_sync_a,
            dt1_s=dt1_a,
            dt2_s=dt2_a,
            period_s=period_a,
            valid1=valid1_a,
            valid2=valid2_a,
            weak=weak_a,
            quality=quality_a,
            period_change_rms=change_a,
            complete=self.complete,
            n_expected=self.n_expected,
            missing=missing,
            kind=kind,
            receivers=receivers,
            reference_processor=reference_processor,
            host_first_s=self.host_first,
            host_closed_s=self.host_closed,
            host_clock=host_clock,
        )
        return frame, seen, n_invalid
