# The compiled revolution tracker's C interface, for the compiled frame assembler (cimport).

cdef enum:
    REV_OLD = 0
    REV_NEW = 1
    REV_RESTARTED = 2
    REV_DOUBTED = 3


cdef class RevolutionTracker:
    cdef readonly long long last_revolution
    cdef unsigned long long _last_ticks
    cdef bint _has_ticks
    cdef readonly double period_ticks
    cdef readonly long long revolutions
    cdef public long long sweeps
    cdef double _last_sample
    cdef long long _prev_revolution
    cdef unsigned long long _prev_ticks
    cdef bint _has_prev
    cdef double _prev_period
    cdef double _prev_sample
    cdef long long _doubted_revolution
    cdef unsigned long long _doubted_ticks
    cdef bint _has_doubted
    cdef int _implausible_run
    cdef double _change_var
    cdef double _weight_sq
    cdef readonly long long jitter_samples
    cdef readonly double change_rms

    cpdef void forget(self)
    cpdef int observe(self, long long revolution, unsigned long long t_sync, double period) except -1
    cdef void _add_change(self, double change)
    cpdef bint plausible(self, double period) noexcept
    cdef bint _far_back(self, unsigned long long t_sync) noexcept
    cdef bint _continues(self, unsigned long long ticks, unsigned long long t_sync, double period) noexcept
