# cython: language_level=3, boundscheck=False, wraparound=False, cdivision=True, initializedcheck=False
"""`datagram.decode_each`, compiled: each datagram alone, whole valid SWEEPs fused.

The live service's usual frame is a whole valid SWEEP of the usual size. Its
header, fields and CRC are read here straight from the bytes (CRC-16/CCITT-FALSE
by a 256-entry table, as ``binascii.crc_hqx(data, 0xFFFF)``), its `Sweep` is
filled from them field by field in C (`sweep.pxd`), and its accounting goes
straight to the processor's counters, with in-order runs of seqs counted in
bulk. Every other frame, valid or not, goes through `frame_datagram`'s and
`FrameAccounting.decode`'s own functions (`check_frame`, `count_reject`,
``accounting.decode``), so there is one definition of the receiver rules; the
fused path only ever accepts frames they accept (the tests compare the two).
"""

from wmps_acq.protocol.sweep cimport Sweep

from wmps_acq.protocol.decode import FrameCheck, check_frame
from wmps_acq.protocol.messages import CRC_SIZE, HEADER_SIZE, SYNC, VERSION, MessageType
from wmps_acq.protocol.stream import count_reject

cdef unsigned short CRC_TABLE[256]
cdef int _i, _b
cdef unsigned short _r
for _i in range(256):
    _r = _i << 8
    for _b in range(8):
        _r = ((_r << 1) ^ 0x1021) if (_r & 0x8000) else (_r << 1)
    CRC_TABLE[_i] = _r

cdef Py_ssize_t SWEEP_PAYLOAD = Sweep.LAYOUT.size
cdef Py_ssize_t SWEEP_CRC_END = HEADER_SIZE + SWEEP_PAYLOAD  # the CRC covers [2, this)
cdef Py_ssize_t SWEEP_FRAME_SIZE = SWEEP_CRC_END + CRC_SIZE
cdef unsigned char SYNC0 = SYNC[0], SYNC1 = SYNC[1], VERSION_BYTE = VERSION
cdef unsigned char SWEEP_TYPE_BYTE = int(MessageType.SWEEP)
SWEEP_TYPE = int(MessageType.SWEEP)  # a plain int key in `ProcessorStats.frames`
assert HEADER_SIZE == 8 and SWEEP_PAYLOAD == 30 and CRC_SIZE == 2  # the reads below
CHECK_OK = FrameCheck.OK


cdef inline unsigned int _u16(const unsigned char* p) noexcept nogil:
    return p[0] | (<unsigned int> p[1] << 8)


cdef inline unsigned long long _u32(const unsigned char* p) noexcept nogil:
    return p[0] | (<unsigned long long> p[1] << 8) | (<unsigned long long> p[2] << 16) | (
        <unsigned long long> p[3] << 24
    )


cdef inline unsigned long long _u64(const unsigned char* p) noexcept nogil:
    return _u32(p) | (_u32(p + 4) << 32)


cdef inline unsigned int _crc(const unsigned char* p, Py_ssize_t n) noexcept nogil:
    cdef unsigned int crc = 0xFFFF
    cdef Py_ssize_t i
    for i in range(n):
        crc = ((crc << 8) & 0xFFFF) ^ CRC_TABLE[((crc >> 8) ^ p[i]) & 0xFF]
    return crc


def decode_each(datagrams, str source, accounting, stats):
    """Each datagram alone: `frame_datagram`, then `FrameAccounting.decode` of each frame,
    with whole valid SWEEPs on the fused path; ``(valid frames, messages)`` per datagram.

    The processor of the previous fused SWEEP (consecutive frames nearly always share
    it, across datagrams too) and its in-order run are kept: `run` frames with the seqs
    after its tracker's newest one, not yet counted (`count_run` adds them, as that many
    in-order ``observe`` calls would; nothing else reads the counters before it does).
    A run only follows a frame `FrameAccounting.admit` took (``source`` holds the id), and
    every other frame asks it again: a SWEEP of an id another input holds is discarded
    (kept in ``frames``, for recording, but not decoded) and counted, as ``decode`` does.
    """
    cdef list out = [], frames, messages
    cdef bytes data
    cdef const unsigned char* b
    cdef const unsigned char* f
    cdef Py_ssize_t end, pos, size
    cdef long long pid_cached = -1, expect = -1, pid, seq
    cdef long long run = 0
    cdef bint noted = False
    cdef object proc = None, tracker, last, check, message
    for item in datagrams:
        data = item if type(item) is bytes else bytes(item)  # frames are slices of it
        b = data
        end = len(data)
        stats.datagrams += 1
        stats.bytes_in += end
        frames = []
        messages = []
        pos = 0
        while pos < end:
            f = b + pos
            if (
                end - pos >= SWEEP_FRAME_SIZE and f[0] == SYNC0 and f[1] == SYNC1
                and f[2] == VERSION_BYTE and f[3] == SWEEP_TYPE_BYTE
                and _u16(f + 4) == SWEEP_PAYLOAD
                and _crc(f + 2, SWEEP_CRC_END - 2) == _u16(f + SWEEP_CRC_END)
            ):
                seq = _u16(f + 6)
                pid = _u16(f + 8)
                frames.append(data[pos : pos + SWEEP_FRAME_SIZE])
                if seq == expect and pid == pid_cached:
                    messages.append(_sweep(f))
                    pos += SWEEP_FRAME_SIZE
                    run += 1
                    expect = (expect + 1) & 0xFFFF
                    continue
                if run:
                    count_run(proc, run)
                    run = 0
                if pid != pid_cached:
                    pid_cached = pid
                    proc = accounting.processor(pid)
                    noted = False
                if proc is None:
                    messages.append(_sweep(f))
                    accounting.untracked_frames += 1
                    expect = -1
                elif not accounting.admit(proc, source, False):
                    expect = -1  # another input holds this processor id: discarded, counted
                else:
                    if not noted:
                        accounting.note_source(source, pid)
                        noted = True
                    messages.append(_sweep(f))
                    proc.frames[SWEEP_TYPE] += 1
                    tracker = proc.sequence
                    tracker.observe(seq, False, _u64(f + 16))  # t_sync: may place it (outages)
                    last = tracker.last_seq
                    expect = -1 if last is None else (last + 1) & 0xFFFF
                pos += SWEEP_FRAME_SIZE
                continue
            if run:  # the general path may account this processor too: count the run first
                count_run(proc, run)
                run = 0
            expect = -1
            check, size = check_frame(data, pos)
            if check is not CHECK_OK:
                count_reject(stats, check)
                stats.bytes_skipped += end - pos
                break
            frame = data[pos : pos + size]
            frames.append(frame)
            pos += size
            message = accounting.decode(frame, source, stats)
            if message is not None:
                messages.append(message)
        stats.frames_ok += len(frames)
        out.append((frames, messages))
    if run:
        count_run(proc, run)
    return out


cdef Sweep _sweep(const unsigned char* f):
    """The `Sweep` of a whole valid SWEEP frame at ``f``, its C fields filled from the bytes
    (``Sweep.LAYOUT`` after the 8-byte header) without a Python int for any of them."""
    cdef Sweep s = Sweep.__new__(Sweep)
    s.processor_id = _u16(f + 8)
    s.channel = f[10]
    s.transmitter_id = f[11]
    s.revolution = <unsigned int> _u32(f + 12)
    s.t_sync = _u64(f + 16)
    s.dt1 = <unsigned int> _u32(f + 24)
    s.dt2 = <unsigned int> _u32(f + 28)
    s.period = <unsigned int> _u32(f + 32)
    s.flags = f[36]
    s.quality = f[37]
    return s


cdef count_run(proc, long long run):
    """Account ``run`` in-order SWEEPs of ``proc`` (which `decode_each` has seen)."""
    assert proc is not None
    proc.frames[SWEEP_TYPE] += run
    proc.sequence.skip_in_order(run)
