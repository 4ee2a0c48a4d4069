# The compiled open cycle's C interface, for the compiled cycle grid (cimport).

cdef enum:
    FIELDS = 10  # of `open_cycle.Row`


cdef struct Key:
    unsigned long long t_sync
    long long rt_plus_1  # 0: an empty slot


cdef class OpenCycle:
    cdef readonly long long index
    cdef readonly long long ref
    cdef public double t_start, t_end, host_first, host_closed, deadline
    cdef public frozenset expected
    cdef readonly object n_expected
    cdef long long _need  # n_expected clipped to a C integer, for the per-sweep test
    cdef public long long hits
    cdef public bint closed, complete
    cdef double* _rows
    cdef Py_ssize_t n_rows, _capacity
    cdef Key* _keys
    cdef Py_ssize_t _key_slots

    cdef void set_expected(self, frozenset expected, object n_expected) except *
    cdef bint add_key(self, unsigned long long t_sync, long long rt, bint insert) except -1
    cdef void _insert(self, unsigned long long t_sync, long long rt_plus_1) noexcept
    cdef int append(
        self, double r, double tx, double t, double dt1, double dt2, double scale,
        double period_s, double flags, double quality, double change,
    ) except -1
