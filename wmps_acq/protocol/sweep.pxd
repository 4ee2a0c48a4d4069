# The compiled SWEEP message's C layout, for the decoder and the frame assembler (cimport).

cdef class Sweep:
    cdef public unsigned short processor_id
    cdef public unsigned char channel
    cdef public unsigned char transmitter_id
    cdef public unsigned int revolution
    cdef public unsigned long long t_sync
    cdef public unsigned int dt1
    cdef public unsigned int dt2
    cdef public unsigned int period
    cdef public unsigned char flags
    cdef public unsigned char quality
