# The compiled cycle grid's C interface, for the compiled frame assembler (cimport).

from wmps_acq.assembler.open_cycle cimport OpenCycle


cdef class _TxPhase:
    cdef double last_t, next_t, period, seen_from
    cdef long long n

    cdef void advance(self, double t, double period, double gap) noexcept


cdef class _Segment:
    cdef long long ref, k_from, anchor_k
    cdef double t_from, anchor_t, period


cdef class ObjectCycles:
    cdef readonly str name, kind
    cdef readonly tuple receivers
    cdef readonly long long reference_processor
    cdef readonly double next_due
    cdef readonly long long sweeps_accepted
    cdef object _cfg, _stats, _host_clock
    cdef long long _max_rows, _max_open_cycles, _max_cycles_ahead, _resync_after
    cdef double _deadline_s, _warmup_s, _reference_lost_periods
    cdef dict _phase, _open, _per_tx
    cdef list _segs
    cdef _Segment _seg
    cdef long long _floor, _k_max, _max_tx, _far_run
    cdef double _host_k_max, _max_t, _first_t
    cdef object _history
    cdef frozenset _expected
    cdef set _late_rts

    cdef int add(
        self, list out, long long r, long long tx, double t, double period_s,
        double sweep_period_s, double dt1, double dt2, double scale, double flags,
        double quality, double change, unsigned long long t_sync, double host,
    ) except -1
    cdef list _warm_up(self, long long tx, double t, double period_s, _TxPhase ph, bint new_rev)
    cdef list _before_grid(self, double t)
    cdef bint _plausible(self, list out, long long k, double host) except -1
    cdef bint _index_of(self, long long tx, double t, long long* k) noexcept
    cdef double _ahead_limit(self, double host) noexcept
    cdef void _observe(self, long long tx, double t, double period_s, _TxPhase ph) except *
    cdef list _visible(self)
    cdef void _maybe_start(self) except *
    cdef void _maintain_reference(self, long long tx, double t, long long k) except *
    cdef void _switch(self, long long ref) except *
    cdef OpenCycle _create(self, list out, long long k, double host)
    cdef void _expect(self, OpenCycle cyc) except *
    cdef object _strobes_in(
        self, long long tx, long long ref, long long nxt, double start, double end
    )
    cdef void _close(self, OpenCycle cyc, double host, bint complete) except *
    cdef list _release(self)
    cdef void _learn(self, frozenset seen) except *
    cdef object _frame(self, OpenCycle cyc)
    cdef void _late(self, long long rt) except *
