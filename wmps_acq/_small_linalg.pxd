# cython: language_level=3
"""Small dense linear algebra in C for the compiled kernels (`*_kernel.pyx`), inline.

The kernels work on 3x3 rotations and 6x6 systems per cycle, where calling LAPACK
through numpy costs more than the arithmetic. Matrices are row-major C arrays.
"""

from libc.math cimport atan2, cos, fabs, sin, sqrt


cdef inline bint lu_solve(double* A, double* B, Py_ssize_t n, Py_ssize_t m) noexcept nogil:
    """``B <- A^-1 B`` in place (A n x n, B n x m) by Gaussian elimination with partial
    pivoting, as numpy's LU solve; A is overwritten. False when A is exactly singular."""
    cdef Py_ssize_t i, j, k, piv
    cdef double f, t
    for k in range(n):
        piv = k
        for i in range(k + 1, n):
            if fabs(A[n * i + k]) > fabs(A[n * piv + k]):
                piv = i
        if A[n * piv + k] == 0.0:
            return False
        if piv != k:
            for j in range(n):
                t = A[n * k + j]
                A[n * k + j] = A[n * piv + j]
                A[n * piv + j] = t
            for j in range(m):
                t = B[m * k + j]
                B[m * k + j] = B[m * piv + j]
                B[m * piv + j] = t
        for i in range(k + 1, n):
            f = A[n * i + k] / A[n * k + k]
            for j in range(k, n):
                A[n * i + j] = A[n * i + j] - f * A[n * k + j]
            for j in range(m):
                B[m * i + j] = B[m * i + j] - f * B[m * k + j]
    for k in range(n - 1, -1, -1):
        for j in range(m):
            t = B[m * k + j]
            for i in range(k + 1, n):
                t = t - A[n * k + i] * B[m * i + j]
            B[m * k + j] = t / A[n * k + k]
    return True


cdef inline void gram6(const double[:, :] J, double* H) noexcept nogil:
    """``H = J^T J`` (6 x 6, row-major) of J (N x 6): the normal matrix of a weighted
    Jacobian (each element summed over the rows in order)."""
    cdef Py_ssize_t n = J.shape[0], i, j, k
    cdef double acc
    for i in range(6):
        for j in range(i, 6):
            acc = 0.0
            for k in range(n):
                acc = acc + J[k, i] * J[k, j]
            H[6 * i + j] = acc
            H[6 * j + i] = acc


cdef inline void product6(
    const double* X, const double* Y, bint y_transposed, double* out
) noexcept nogil:
    """``out = X Y`` or ``X Y^T`` (6 x 6, row-major)."""
    cdef Py_ssize_t i, j, k
    cdef double acc
    for i in range(6):
        for j in range(6):
            acc = 0.0
            for k in range(6):
                acc = acc + X[6 * i + k] * (Y[6 * j + k] if y_transposed else Y[6 * k + j])
            out[6 * i + j] = acc


cdef inline void contract6(
    const double* C, double x, double y, double z, double* out
) noexcept nogil:
    """``out = A C A^T`` with ``A = [[I, 0], [[l]x, I]]``, l = (x, y, z): a pose covariance
    (rotation, then translation) of a point moved to one ``l`` away from it, to first
    order ``dT = dt + [l]x w`` (`solvers.model.contract_covariance`)."""
    cdef double A[36]
    cdef double AC[36]
    cdef Py_ssize_t i
    for i in range(36):
        A[i] = 0.0
    for i in range(6):
        A[7 * i] = 1.0
    A[6 * 3 + 1] = -z
    A[6 * 3 + 2] = y
    A[6 * 4 + 0] = z
    A[6 * 4 + 2] = -x
    A[6 * 5 + 0] = -y
    A[6 * 5 + 1] = x
    product6(A, C, False, AC)
    product6(AC, A, True, out)


cdef inline void exp_so3(double wx, double wy, double wz, double* E) noexcept nogil:
    """``E = exp([w]x)`` (3 x 3) by Rodrigues, the series below 1e-4 rad (`lm.exp_so3`)."""
    cdef double a2 = wx * wx + wy * wy + wz * wz, a, A, B
    if a2 < 1e-8:
        A = 1.0 - a2 / 6.0
        B = 0.5 - a2 / 24.0
    else:
        a = sqrt(a2)
        A = sin(a) / a
        B = (1.0 - cos(a)) / a2
    E[0] = 1.0 - B * (wy * wy + wz * wz)
    E[1] = B * wx * wy - A * wz
    E[2] = B * wx * wz + A * wy
    E[3] = B * wx * wy + A * wz
    E[4] = 1.0 - B * (wx * wx + wz * wz)
    E[5] = B * wy * wz - A * wx
    E[6] = B * wx * wz - A * wy
    E[7] = B * wy * wz + A * wx
    E[8] = 1.0 - B * (wx * wx + wy * wy)


cdef inline void log_so3(const double* R, double* w) noexcept nogil:
    """``w = log(R)`` (3,), the rotation vector of R (3 x 3, angle below pi)."""
    cdef double wx = 0.5 * (R[7] - R[5]), wy = 0.5 * (R[2] - R[6]), wz = 0.5 * (R[3] - R[1])
    cdef double s = sqrt(wx * wx + wy * wy + wz * wz)  # sin(angle)
    cdef double angle = atan2(s, 0.5 * (R[0] + R[4] + R[8] - 1.0))
    cdef double k = angle / s if s > 1e-12 else 1.0
    w[0] = k * wx
    w[1] = k * wy
    w[2] = k * wz


cdef inline void symmetric_eigen(double* A, double* V, Py_ssize_t n) noexcept nogil:
    """Eigen-decomposition of the symmetric A (n x n) by cyclic Jacobi rotations: on return
    A's diagonal holds the eigenvalues (unordered) and V's columns the eigenvectors.

    For the 6 x 6 information matrices here Jacobi converges in a handful of sweeps,
    with eigenvalues as accurate as LAPACK's (absolute error ~eps * |A|), at a small
    fraction of the cost of `numpy.linalg.eigh`'s call on such a matrix.
    """
    cdef Py_ssize_t p, q, k, sweep
    cdef double off, diag, apq, theta, t, c, s, akp, akq, app, aqq
    for p in range(n):
        for q in range(n):
            V[n * p + q] = 1.0 if p == q else 0.0
    for sweep in range(64):
        off = 0.0
        diag = 0.0
        for p in range(n):
            diag += A[n * p + p] * A[n * p + p]
            for q in range(p + 1, n):
                off += A[n * p + q] * A[n * p + q]
        if off <= 1e-36 * diag or off == 0.0:
            return
        for p in range(n - 1):
            for q in range(p + 1, n):
                apq = A[n * p + q]
                if apq == 0.0:
                    continue
                app = A[n * p + p]
                aqq = A[n * q + q]
                theta = (aqq - app) / (2.0 * apq)
                t = 1.0 / (fabs(theta) + sqrt(theta * theta + 1.0))
                if theta < 0.0:
                    t = -t
                c = 1.0 / sqrt(t * t + 1.0)
                s = t * c
                for k in range(n):  # A <- A J (columns p, q)
                    akp = A[n * k + p]
                    akq = A[n * k + q]
                    A[n * k + p] = c * akp - s * akq
                    A[n * k + q] = s * akp + c * akq
                for k in range(n):  # A <- J^T A (rows p, q)
                    akp = A[n * p + k]
                    akq = A[n * q + k]
                    A[n * p + k] = c * akp - s * akq
                    A[n * q + k] = s * akp + c * akq
                A[n * p + q] = 0.0
                A[n * q + p] = 0.0
                for k in range(n):  # V <- V J
                    akp = V[n * k + p]
                    akq = V[n * k + q]
                    V[n * k + p] = c * akp - s * akq
                    V[n * k + q] = s * akp + c * akq
