# cython: language_level=3, boundscheck=False, wraparound=False, cdivision=True, initializedcheck=False
"""`cycle_planes.planes_from_cycle`'s per-crossing work, compiled.

For every valid crossing of a cycle from a calibrated transmitter, in the
module's row order (plane 1 of every sweep, then plane 2): the scan angle
(`geometry.scan_angle`), the global plane, its tangent and pivot
(`geometry.TransmitterArray.planes`, seed paper Eqs. 1-5), the crossing time,
its noise, and the label of its transmitter revolution. One cycle is ~100
crossings, where numpy's per-call overhead, not the arithmetic, took the time
(~130 us per cycle in numpy).
"""

from libc.math cimport M_PI, cos, hypot, sin
from libc.stdlib cimport free, malloc

import numpy as np

#: Largest (receivers x transmitter ids) table `planes_per_receiver` counts in.
cdef long long DENSE_MAX = 1 << 16


def crossing_planes(
    const long long[:] tx_row, const long long[:] receiver, const double[:] t_sync_s,
    const double[:] dt1_s, const double[:] dt2_s, const double[:] period_s,
    const unsigned char[:] valid1, const unsigned char[:] valid2,
    const unsigned char[:] weak, const double[:] period_change_rms,
    const double[:, :, :] normals_tx, const double[:, :] offsets_tx,
    const double[:, :, :] R_tx2glob, const double[:, :] T_tx2glob_mm,
    const double[:] omega_nominal_rad_s,
    double sigma_theta_rad, double weak_factor, double shared_per_theta,
    bint measured_jitter, double same_revolution_s,
    double[:, ::1] normals, double[::1] offsets, double[:, ::1] tangents,
    double[:, ::1] pivots, long long[::1] out_receiver, long long[::1] out_tx_row,
    long long[::1] out_plane, double[::1] time_s, double[::1] sigma, double[::1] shared,
    double[::1] own, long long[::1] revolution,
):
    """Fill the output rows (room for two per sweep); returns ``(rows, unknown
    transmitter crossings, invalid angles, any shared noise)``.

    The shared noise of a crossing is ``shared_per_theta * theta``, or with
    ``measured_jitter`` its sweep's ``period_change_rms * theta``. Revolutions
    are labelled densely in the order of (transmitter row, strobe time); strobes
    of one transmitter within ``same_revolution_s`` of the one before are one
    revolution.
    """
    cdef Py_ssize_t n_sweeps = tx_row.shape[0], m = 0, k, i, j, plane
    cdef long long row
    cdef int n_unknown = 0, n_invalid = 0
    cdef bint any_shared = False, valid
    cdef double dt, period, theta, c, s, n0, n1, n2, r0, r1, d0, d1
    # Scratch for the revolution labels: the rows' sort order and strobe times.
    cdef Py_ssize_t* order = <Py_ssize_t*> malloc(max(2 * n_sweeps, 1) * sizeof(Py_ssize_t))
    cdef double* strobe_s = <double*> malloc(max(2 * n_sweeps, 1) * sizeof(double))
    # Per transmitter row: where its run of rows ends in `order` (a counting sort's offsets).
    cdef Py_ssize_t n_tx = normals_tx.shape[0], lo
    cdef Py_ssize_t* bucket_end = <Py_ssize_t*> malloc((n_tx + 1) * sizeof(Py_ssize_t))
    try:
        if order == NULL or strobe_s == NULL or bucket_end == NULL:
            raise MemoryError()
        with nogil:
            for plane in range(2):
                for k in range(n_sweeps):
                    valid = valid1[k] if plane == 0 else valid2[k]
                    if not valid:
                        continue
                    row = tx_row[k]
                    if row < 0:
                        n_unknown += 1
                        continue
                    dt = dt1_s[k] if plane == 0 else dt2_s[k]
                    period = period_s[k]
                    if period > 0.0:
                        theta = 2.0 * M_PI * dt / period
                    else:
                        theta = omega_nominal_rad_s[row] * dt
                    if not (dt >= 0.0 and theta >= 0.0 and theta < 2.0 * M_PI):  # NaN too
                        n_invalid += 1
                        continue
                    c = cos(theta)
                    s = sin(theta)
                    n0 = normals_tx[row, plane, 0]
                    n1 = normals_tx[row, plane, 1]
                    n2 = normals_tx[row, plane, 2]
                    # Rz(theta) n and its derivative d/dtheta, then into the global frame.
                    r0 = c * n0 - s * n1
                    r1 = s * n0 + c * n1
                    d0 = -s * n0 - c * n1
                    d1 = r0
                    offsets[m] = offsets_tx[row, plane]
                    for i in range(3):
                        normals[m, i] = R_tx2glob[row, i, 0] * r0 + R_tx2glob[row, i, 1] * r1 + R_tx2glob[row, i, 2] * n2
                        tangents[m, i] = R_tx2glob[row, i, 0] * d0 + R_tx2glob[row, i, 1] * d1
                        pivots[m, i] = T_tx2glob_mm[row, i]
                        offsets[m] = offsets[m] - normals[m, i] * pivots[m, i]
                    out_receiver[m] = receiver[k]
                    out_tx_row[m] = row
                    out_plane[m] = plane + 1
                    time_s[m] = t_sync_s[k] + dt
                    own[m] = (weak_factor if weak[k] else 1.0) * sigma_theta_rad
                    shared[m] = (period_change_rms[k] if measured_jitter else shared_per_theta) * theta
                    any_shared = any_shared or shared[m] != 0.0
                    sigma[m] = hypot(own[m], shared[m])
                    order[m] = m
                    strobe_s[m] = t_sync_s[k]
                    m += 1
            # Revolutions: the rows in a stable order by (transmitter row, strobe), then a
            # new label wherever the transmitter changes or the strobe jumps. The rows come
            # receiver by receiver, so one insertion sort of all of them moves each row past
            # ~m/2 others (~25 us at 256 rows); a stable counting sort by transmitter row,
            # then an insertion sort by strobe within each transmitter's few rows, gives the
            # same order in O(m + rows per transmitter squared).
            for i in range(n_tx + 1):
                bucket_end[i] = 0
            for i in range(m):
                bucket_end[out_tx_row[i] + 1] += 1
            for i in range(n_tx):
                bucket_end[i + 1] += bucket_end[i]
            for i in range(m):  # rows in index order: stable
                order[bucket_end[out_tx_row[i]]] = i
                bucket_end[out_tx_row[i]] += 1
            lo = 0
            for row in range(n_tx):  # bucket_end[row] is now the end of row's run
                for i in range(lo + 1, bucket_end[row]):
                    k = order[i]
                    j = i - 1
                    while j >= lo and strobe_s[order[j]] > strobe_s[k]:
                        order[j + 1] = order[j]
                        j -= 1
                    order[j + 1] = k
                lo = bucket_end[row]
            for i in range(m):
                k = order[i]
                if i == 0:
                    revolution[k] = 0
                elif (
                    out_tx_row[k] != out_tx_row[order[i - 1]]
                    or strobe_s[k] - strobe_s[order[i - 1]] > same_revolution_s
                ):
                    revolution[k] = revolution[order[i - 1]] + 1
                else:
                    revolution[k] = revolution[order[i - 1]]
    finally:
        free(order)
        free(strobe_s)
        free(bucket_end)
    return m, n_unknown, n_invalid, any_shared


def planes_per_receiver(const long long[:] receiver, const long long[:] transmitter,
                        const long long[:] rows):
    """``{receiver index: {transmitter id: planes}}`` of the rows ``rows``, both levels in
    ascending order (a pose's visibility, `CycleResult.planes_per_receiver`): counted in
    a dense table when the indices and ids are small and non-negative (always, for
    the wire's 8-bit transmitter ids), else in dictionaries."""
    cdef Py_ssize_t n = rows.shape[0], i, k
    cdef long long r, t, r_max = 0, t_max = 0, width
    cdef bint dense = True
    cdef dict out = {}
    cdef dict per_tx
    cdef long long[:] counts
    for i in range(n):
        k = rows[i]
        r, t = receiver[k], transmitter[k]
        if r < 0 or t < 0:
            dense = False
        r_max = max(r_max, r)
        t_max = max(t_max, t)
    if not dense or (r_max + 1) * (t_max + 1) > DENSE_MAX:
        for i in range(n):
            k = rows[i]
            per_tx = out.setdefault(receiver[k], {})
            per_tx[transmitter[k]] = per_tx.get(transmitter[k], 0) + 1
        return {key: dict(sorted(value.items())) for key, value in sorted(out.items())}
    width = t_max + 1
    counts = np.zeros((r_max + 1) * width, dtype=np.int64)
    for i in range(n):
        k = rows[i]
        counts[receiver[k] * width + transmitter[k]] += 1
    for r in range(r_max + 1):
        per_tx = None
        for t in range(width):
            if counts[r * width + t]:
                if per_tx is None:
                    per_tx = out[r] = {}
                per_tx[t] = counts[r * width + t]
    return out
