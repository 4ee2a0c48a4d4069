# cython: language_level=3, boundscheck=False, wraparound=False, cdivision=True, initializedcheck=False
"""A pose's covariance and conditioning from its weighted Jacobian, compiled (`model.py`).

Every pose the service publishes needs the 6 x 6 information matrix, its
eigenvalues (the refusal test's condition number), its inverse (the
covariance) mapped to the contract's parametrisation, and in robust mode the
rows' leverages. On numpy that was ~15 calls on 6 x 6 matrices per cycle (~70 us,
`eigh` alone ~25 us), for ~2,000 multiplications; here it is one loop each.
Scaling, eigen-decomposition and mapping are the ones `model.information`
documents.
"""

from libc.math cimport INFINITY, fabs, sqrt

from wmps_acq._small_linalg cimport contract6, gram6, symmetric_eigen

cdef double EPS = 2.220446049250313e-16


cdef double _scaled_eigen(const double* H, double radius, double* lam, double* V) noexcept nogil:
    """Eigen-decomposition of ``H / (s s^T)``, s = (radius x 3, 1 x 3); returns the condition
    number of its square root (inf when it is singular to rounding, as `model` defines it)."""
    cdef double A[36]
    cdef double s[6]
    cdef Py_ssize_t i, j
    cdef double lo, hi
    for i in range(6):
        s[i] = radius if i < 3 else 1.0
    for i in range(6):
        for j in range(6):
            A[6 * i + j] = H[6 * i + j] / (s[i] * s[j])
    symmetric_eigen(A, V, 6)
    lo = INFINITY
    hi = -INFINITY
    for i in range(6):
        lam[i] = A[7 * i]
        lo = min(lo, lam[i])
        hi = max(hi, lam[i])
    if not hi > 0.0 or lo <= hi * EPS * 10.0:
        return INFINITY
    return sqrt(hi / lo)


def information_into(
    const double[:, :] Jw, const double[:] lever_arm, double radius_mm,
    double[:, ::1] covariance, double[:, ::1] covariance_centred,
):
    """Fill the contract covariance and the centred one (inf when singular); return the
    condition number of the scaled square-root information."""
    cdef double H[36]
    cdef double lam[6]
    cdef double V[36]
    cdef double s[6]
    cdef double cond, acc
    cdef Py_ssize_t i, j, k
    if Jw.shape[1] != 6 or lever_arm.shape[0] != 3:
        raise ValueError("information_into needs Jw (N, 6) and a lever arm (3,)")
    with nogil:
        gram6(Jw, H)
        cond = _scaled_eigen(H, radius_mm, lam, V)
        if cond == INFINITY:
            for i in range(6):
                for j in range(6):
                    covariance[i, j] = INFINITY
                    covariance_centred[i, j] = INFINITY
        else:
            for i in range(6):
                s[i] = radius_mm if i < 3 else 1.0
            for i in range(6):
                for j in range(6):
                    acc = 0.0
                    for k in range(6):
                        acc = acc + V[6 * i + k] * V[6 * j + k] / lam[k]
                    covariance_centred[i, j] = acc / (s[i] * s[j])
            contract6(&covariance_centred[0, 0], lever_arm[0], lever_arm[1], lever_arm[2],
                      &covariance[0, 0])
    return cond


def scaled_condition(const double[:, ::1] information, double radius_mm):
    """`information_into`'s condition number alone, from ``Jw^T Jw`` (6, 6)."""
    cdef double lam[6]
    cdef double V[36]
    if information.shape[0] != 6 or information.shape[1] != 6:
        raise ValueError("scaled_condition needs a (6, 6) information matrix")
    return _scaled_eigen(&information[0, 0], radius_mm, lam, V)


def contract_into(const double[:, ::1] covariance_centred, const double[:] lever_arm,
                  double[:, ::1] out):
    """``out`` = the covariance of (w, dt) about c mapped to the contract's (w, T)."""
    if covariance_centred.shape[0] != 6 or covariance_centred.shape[1] != 6 or (
        lever_arm.shape[0] != 3
    ):
        raise ValueError("contract_into needs a (6, 6) covariance and a lever arm (3,)")
    contract6(&covariance_centred[0, 0], lever_arm[0], lever_arm[1], lever_arm[2], &out[0, 0])


def worst_deleted_z(const double[:, :] Jw, const double[:] z, const double[:, ::1] cov):
    """Largest ``|z_i| / (1 - h_i)``, h_i = Jw_i cov Jw_i^T (`all_planes._Problem.worst_deleted_z`);
    inf when a row has no redundancy (1 - h_i <= 1e-9) or a result is not finite."""
    if Jw.shape[1] != 6 or z.shape[0] != Jw.shape[0] or cov.shape[0] != 6 or cov.shape[1] != 6:
        raise ValueError("worst_deleted_z needs Jw (N, 6), z (N,) and cov (6, 6)")
    return _worst_deleted_z(Jw, z, cov)


cdef double _worst_deleted_z(
    const double[:, :] Jw, const double[:] z, const double[:, ::1] cov
) noexcept nogil:
    cdef Py_ssize_t i, j, k
    cdef double h, acc, free, value, worst = 0.0
    for i in range(Jw.shape[0]):
        h = 0.0
        for j in range(6):
            acc = 0.0
            for k in range(6):
                acc = acc + Jw[i, k] * cov[k, j]
            h = h + acc * Jw[i, j]
        free = 1.0 - h
        if not free > 1e-9:
            return INFINITY
        value = fabs(z[i]) / free
        if not value < INFINITY:  # inf or NaN: not a usable residual
            return INFINITY
        worst = max(worst, value)
    return worst
