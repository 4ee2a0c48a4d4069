# The compiled revolution tracker's C interface, for the compiled frame assembler (cimport).

cdef enum:
    REV_OLD = 0
    REV_NEW = 1
    REV_RESTARTED = 2


cdef class RevolutionTracker:
    cdef readonly long long last_revolution
    cdef unsigned long long _last_ticks
    cdef bint _has_ticks
    cdef readonly double period_ticks
    cdef readonly long long revolutions
    cdef public long long sweeps
    cdef double _last_sample
    cdef double _change_var
    cdef readonly long long jitter_samples
    cdef readonly double change_rms

    cpdef void forget(self)
    cpdef int observe(self, long long revolution, unsigned long long t_sync, double period) except -1
    cdef void _add_change(self, double change)
