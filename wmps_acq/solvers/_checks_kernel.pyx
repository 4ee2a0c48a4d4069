# cython: language_level=3, boundscheck=False, wraparound=False, cdivision=True, initializedcheck=False
"""`common.check_inputs`'s scan of the rows, compiled.

Every solve checks its planes twice (the tracker's step and the strategy it
calls): receiver indices in range, every number finite, every sigma positive.
On numpy that is eight reductions per check (~20 us a cycle each time); here one
pass over the rows.
"""

from libc.math cimport isfinite

#: `rows_defect` results.
OK, RECEIVER_OUT_OF_RANGE, NOT_FINITE = 0, 1, 2


def rows_defect(
    const double[:, :] normals, const double[:] offsets, const double[:, :] tangents,
    const double[:, :] pivots, const double[:] sigma_theta_rad, const double[:] time_s,
    const long long[:] receiver, long long n_receivers,
):
    """OK, or the first defect found: RECEIVER_OUT_OF_RANGE (a row names no receiver of the
    object), NOT_FINITE (a non-finite number, crossing times included, or a sigma <= 0)."""
    cdef Py_ssize_t n = offsets.shape[0], k, j
    cdef bint in_range = True, finite = True
    if (
        normals.shape[0] != n or tangents.shape[0] != n or pivots.shape[0] != n
        or sigma_theta_rad.shape[0] != n or time_s.shape[0] != n or receiver.shape[0] != n
        or normals.shape[1] != 3 or tangents.shape[1] != 3 or pivots.shape[1] != 3
    ):
        raise ValueError("plane rows of different lengths, or vectors that are not 3-D")
    with nogil:
        for k in range(n):
            in_range = in_range and 0 <= receiver[k] < n_receivers
        for k in range(n):
            finite = finite and isfinite(offsets[k]) and sigma_theta_rad[k] > 0.0
            finite = finite and isfinite(sigma_theta_rad[k]) and isfinite(time_s[k])
            for j in range(3):
                finite = finite and isfinite(normals[k, j]) and isfinite(tangents[k, j])
                finite = finite and isfinite(pivots[k, j])
    if not in_range:
        return RECEIVER_OUT_OF_RANGE
    return OK if finite else NOT_FINITE
