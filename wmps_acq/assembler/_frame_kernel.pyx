# cython: language_level=3, boundscheck=False, wraparound=False, cdivision=True, initializedcheck=False
"""An open cycle's rows to a `CycleFrame`'s arrays, compiled (`OpenCycle.to_frame`).

A cycle holds ~100-250 rows (Python tuples, `open_cycle.Row`); packing them into a
record array and deriving the frame's arrays took ~30 numpy calls per cycle on the
event loop (~45 us). Every field is read as a double, as the frame's arrays take
them, so a hand-made row with a float or a huge int converts as ``float(x)`` does.
"""

from libc.stdlib cimport free, malloc, qsort


cdef enum:
    FIELDS = 10  # of `open_cycle.Row`


cdef struct Key:
    double receiver
    double transmitter
    double t
    Py_ssize_t row


cdef int _compare(const void* a, const void* b) noexcept nogil:
    """(receiver, transmitter, t), then the row's order (no two rows compare equal)."""
    cdef const Key* x = <const Key*> a
    cdef const Key* y = <const Key*> b
    if x.receiver != y.receiver:
        return -1 if x.receiver < y.receiver else 1
    if x.transmitter != y.transmitter:
        return -1 if x.transmitter < y.transmitter else 1
    if x.t != y.t:
        return -1 if x.t < y.t else 1
    return -1 if x.row < y.row else (1 if x.row > y.row else 0)


def frame_arrays(
    list rows, long long[:] receiver, long long[:] transmitter,
    double[:] t_sync_s, double[:] dt1_s, double[:] dt2_s, double[:] period_s,
    unsigned char[:] valid1, unsigned char[:] valid2, unsigned char[:] weak,
    unsigned char[:] quality, double[:] period_change_rms,
):
    """Fill the arrays with ``rows`` sorted by (receiver, transmitter, t_sync): delays in
    seconds (``dt * scale``), the validity of each plane (its flag bit, and a delay below
    a known period: spec 1) and the weak flag. Returns the number of planes made invalid
    by their delay."""
    cdef Py_ssize_t n = len(rows), i, k, j
    cdef tuple row
    cdef long long flags
    cdef int n_invalid = 0
    cdef double period
    cdef bint bit
    cdef Key* order = <Key*> malloc(max(n, 1) * sizeof(Key))
    cdef double* values = <double*> malloc(max(n, 1) * FIELDS * sizeof(double))
    try:
        if order == NULL or values == NULL:
            raise MemoryError()
        for i in range(n):
            row = <tuple?> rows[i]
            if len(row) != FIELDS:
                raise ValueError(f"a cycle row has {len(row)} fields, not {FIELDS}")
            for j in range(FIELDS):
                values[FIELDS * i + j] = row[j]
        with nogil:
            for i in range(n):
                order[i].receiver = values[FIELDS * i + 0]
                order[i].transmitter = values[FIELDS * i + 1]
                order[i].t = values[FIELDS * i + 2]
                order[i].row = i
            qsort(order, n, sizeof(Key), _compare)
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
    finally:
        free(order)
        free(values)
    return n_invalid
