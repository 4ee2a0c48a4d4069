# cython: language_level=3, boundscheck=False, wraparound=False, cdivision=True, initializedcheck=False
"""The tracker's per-cycle arithmetic, compiled: prediction, the pose update, the
stillness chi-square and the rows' linearisation.

Each was a few dozen numpy calls on 24 x 24 matrices or ~100 rows (`state.predict`
~55 us, the still cycle's pose update ~55 us more, `update.linearise` ~80 us),
where the calls, not the arithmetic, took the time. The model is `state`'s and
`update`'s (their module docstrings): error state ``[dtheta, dx, d deriv[0], ...]``,
D = 6 (K + 1), small matrices as row-major C arrays.
"""

from libc.math cimport cos, fabs, pow, sin, sqrt

from wmps_acq._small_linalg cimport contract6, exp_so3, log_so3, lu_solve

cdef enum:
    # Derivative levels the fixed-size scratch below holds (the tracker uses 1-3).
    MAX_ORDER = 7
    MAX_DIM = 6 * (MAX_ORDER + 1)


cdef void _left_jacobian(double x, double y, double z, double* J) noexcept nogil:
    """``J_l(w) = I + a [w]x + b [w]x^2`` of SO(3) (3 x 3)."""
    cdef double a2 = x * x + y * y + z * z, theta = sqrt(a2), a, b
    if theta < 1e-6:
        a = 0.5
        b = 1.0 / 6.0
    else:
        a = (1.0 - cos(theta)) / (theta * theta)
        b = (theta - sin(theta)) / (theta * theta * theta)
    J[0] = 1.0 + b * (x * x - a2)
    J[1] = -a * z + b * x * y
    J[2] = a * y + b * x * z
    J[3] = a * z + b * x * y
    J[4] = 1.0 + b * (y * y - a2)
    J[5] = -a * x + b * y * z
    J[6] = -a * y + b * x * z
    J[7] = a * x + b * y * z
    J[8] = 1.0 + b * (z * z - a2)


cdef double _factorial(Py_ssize_t k) noexcept nogil:
    cdef double out = 1.0
    cdef Py_ssize_t i
    for i in range(2, k + 1):
        out = out * i
    return out


cdef void _process_noise(
    double dt, Py_ssize_t K, double q_lin, double q_rot, double[:, :] Q
) noexcept nogil:
    """``Q`` (D x D) of white noise on the (K+1)-th derivative, PSD q per axis: the
    (a, b) level block is ``|dt|^p / (p (K-a)! (K-b)!) diag(q)``, p = 2K + 1 - a - b."""
    cdef Py_ssize_t a, b, i, D = 6 * (K + 1)
    cdef double p, block
    for a in range(D):
        for b in range(D):
            Q[a, b] = 0.0
    for a in range(K + 1):
        for b in range(K + 1):
            p = 2 * K + 1 - a - b
            block = pow(fabs(dt), p) / (p * _factorial(K - a) * _factorial(K - b))
            for i in range(6):
                Q[6 * a + i, 6 * b + i] = block * (q_rot if i < 3 else q_lin)


def process_noise_into(double dt, double q_lin, double q_rot, double[:, :] Q):
    """`state.process_noise` into ``Q`` (D x D; the order is D / 6 - 1)."""
    _process_noise(dt, Q.shape[0] // 6 - 1, q_lin, q_rot, Q)


def predict_into(
    const double[:, :] R, const double[:] x, const double[:, :] deriv, const double[:, :] cov,
    double dt, double q_lin, double q_rot,
    double[:, :] R_out, double[:] x_out, double[:, :] deriv_out, double[:, :] cov_out,
):
    """`state.predict` over ``dt`` s: the state moved by its polynomial motion, the
    covariance through the transition F (identity, ``dt^k / k!`` blocks, the rotation
    block E and its rate terms ``J_l c_k``) plus the process noise."""
    cdef Py_ssize_t K = deriv.shape[0], D = 6 * (K + 1), i, j, k, c
    cdef double coeff[MAX_ORDER]
    cdef double ones[MAX_ORDER + 1]
    cdef double step[6]
    cdef double E[9]
    cdef double Jl[9]
    cdef double F[MAX_DIM * MAX_DIM]
    cdef double FP[MAX_DIM * MAX_DIM]
    cdef Py_ssize_t nonzeros[MAX_DIM]
    cdef Py_ssize_t nonzero_cols[MAX_DIM * MAX_DIM]
    cdef double acc, f
    if K > MAX_ORDER:
        raise ValueError(f"at most {MAX_ORDER} derivative levels, not {K}")
    with nogil:
        acc = 1.0
        ones[0] = 1.0
        for k in range(K):
            acc = acc * dt / (k + 1)  # dt^(k+1) / (k+1)!
            coeff[k] = acc
            ones[k + 1] = acc
        for j in range(6):
            acc = 0.0
            for k in range(K):
                acc = acc + coeff[k] * deriv[k, j]
            step[j] = acc
        exp_so3(step[0], step[1], step[2], E)
        _left_jacobian(step[0], step[1], step[2], Jl)
        # F: identity, each level carried into the lower ones by dt^k / k!, the rotation
        # error turned with the step and its rate terms by J_l.
        for i in range(D * D):
            F[i] = 0.0
        for i in range(D):
            F[D * i + i] = 1.0
        for k in range(1, K + 1):
            for i in range(6 * (K + 1 - k)):
                F[D * i + i + 6 * k] = coeff[k - 1]
        for i in range(3):
            for j in range(3):
                F[D * i + j] = E[3 * i + j]
                for k in range(K):
                    F[D * i + 6 * (k + 1) + j] = Jl[3 * i + j] * coeff[k]
        # F P F^T + Q over F's nonzeros only (it is the identity plus a few blocks: about
        # half of each row is zero), listed once per row in ascending column order, so
        # every sum adds the same terms in the same order as the dense product would.
        for i in range(D):
            nonzeros[i] = 0
            for c in range(D):
                if F[D * i + c] != 0.0:
                    nonzero_cols[D * i + nonzeros[i]] = c
                    nonzeros[i] += 1
        for i in range(D):
            for j in range(D):
                FP[D * i + j] = 0.0
            for k in range(nonzeros[i]):
                c = nonzero_cols[D * i + k]
                f = F[D * i + c]
                for j in range(D):
                    FP[D * i + j] = FP[D * i + j] + f * cov[c, j]
        _process_noise(dt, K, q_lin, q_rot, cov_out)
        for i in range(D):
            for j in range(D):
                acc = 0.0
                for k in range(nonzeros[j]):
                    c = nonzero_cols[D * j + k]
                    acc = acc + FP[D * i + c] * F[D * j + c]
                cov_out[i, j] = cov_out[i, j] + acc
        _symmetrise(cov_out)
        _turned_and_moved(E, R, x, &step[3], R_out, x_out)
        for i in range(K):
            for j in range(6):
                acc = 0.0
                for k in range(i, K):
                    acc = acc + ones[k - i] * deriv[k, j]
                deriv_out[i, j] = acc


cdef void _turned_and_moved(
    const double* E, const double[:, :] R, const double[:] x, const double* dx,
    double[:, :] R_out, double[:] x_out,
) noexcept nogil:
    """``R_out = E R``, ``x_out = x + dx``: a pose moved by a step."""
    cdef Py_ssize_t i, j
    for i in range(3):
        for j in range(3):
            R_out[i, j] = E[3 * i] * R[0, j] + E[3 * i + 1] * R[1, j] + E[3 * i + 2] * R[2, j]
        x_out[i] = x[i] + dx[i]


cdef void _symmetrise(double[:, :] M) noexcept nogil:
    cdef Py_ssize_t i, j, n = M.shape[0]
    cdef double m
    for i in range(n):
        for j in range(i + 1, n):
            m = 0.5 * (M[i, j] + M[j, i])
            M[i, j] = m
            M[j, i] = m


def pose_update_into(
    const double[:, :] R, const double[:] x, const double[:, :] deriv, const double[:, :] cov,
    const double[:, :] R_m, const double[:] T_m, const double[:, :] cov_m,
    const double[:] centre,
    double[:, :] R_out, double[:] x_out, double[:, :] deriv_out, double[:, :] cov_out,
):
    """The predicted state (R, x, deriv, cov) updated with a pose measurement: rotation
    R_m, origin T_m and their 6 x 6 covariance ``cov_m`` in the contract's
    parametrisation, the reference point at ``centre`` (object frame). A linear Kalman
    update of the pose block (`Tracker._pose_update`). Returns False, leaving the
    outputs unwritten, when the innovation covariance is singular."""
    cdef bint ok
    if deriv.shape[0] > MAX_ORDER:
        raise ValueError(f"at most {MAX_ORDER} derivative levels, not {deriv.shape[0]}")
    with nogil:
        ok = _pose_update(R, x, deriv, cov, R_m, T_m, cov_m, centre, R_out, x_out, deriv_out, cov_out)
    return ok


cdef bint _pose_update(
    const double[:, :] R, const double[:] x, const double[:, :] deriv, const double[:, :] cov,
    const double[:, :] R_m, const double[:] T_m, const double[:, :] cov_m,
    const double[:] centre,
    double[:, :] R_out, double[:] x_out, double[:, :] deriv_out, double[:, :] cov_out,
) noexcept nogil:
    cdef Py_ssize_t K = deriv.shape[0], D = 6 * (K + 1), i, j, k
    cdef double arm[3]
    cdef double meas[6]
    cdef double C[36]
    cdef double S[36]
    cdef double G[6 * MAX_DIM]  # (6, D): S^-1 P[pose, :], the gain's transpose
    cdef double delta[MAX_DIM]
    cdef double E[9]
    cdef double Rd[9]
    cdef double acc
    for i in range(3):
        arm[i] = R_m[i, 0] * centre[0] + R_m[i, 1] * centre[1] + R_m[i, 2] * centre[2]
    # Innovation: the rotation error log(R_m R^T), the reference point's offset.
    for i in range(3):
        for j in range(3):
            Rd[3 * i + j] = R_m[i, 0] * R[j, 0] + R_m[i, 1] * R[j, 1] + R_m[i, 2] * R[j, 2]
    log_so3(Rd, meas)
    for i in range(3):
        meas[3 + i] = arm[i] + T_m[i] - x[i]
    # The measurement's covariance about the reference point (lever -arm), plus the
    # prediction's: the innovation covariance S.
    for i in range(6):
        for j in range(6):
            C[6 * i + j] = cov_m[i, j]
    contract6(C, -arm[0], -arm[1], -arm[2], S)
    for i in range(6):
        for j in range(6):
            S[6 * i + j] = cov[i, j] + S[6 * i + j]
    # Gain: G = S^-1 P[pose, :] (P symmetric, so the gain is G^T).
    for i in range(6):
        for j in range(D):
            G[D * i + j] = cov[i, j]
    if not lu_solve(S, G, 6, D):
        return False
    for i in range(D):
        acc = 0.0
        for k in range(6):
            acc = acc + G[D * k + i] * meas[k]
        delta[i] = acc
        for j in range(D):
            acc = cov[i, j]
            for k in range(6):
                acc = acc - G[D * k + i] * cov[k, j]
            cov_out[i, j] = acc
    _symmetrise(cov_out)
    exp_so3(delta[0], delta[1], delta[2], E)
    _turned_and_moved(E, R, x, &delta[3], R_out, x_out)
    for i in range(K):
        for j in range(6):
            deriv_out[i, j] = deriv[i, j] + delta[6 + 6 * i + j]
    return True


def shift_chi2(const double[:, :] errors, const double[:, :, :] covs, Py_ssize_t split):
    """Chi-square of the difference of the mean error vectors (6,) of the poses
    ``[split:]`` and ``[:split]`` of a window, each mean's covariance the sum of its
    poses' over their count squared (`stillness`); inf when that is singular."""
    cdef Py_ssize_t n = errors.shape[0], i, j, k
    cdef double na = n - split, nb = split, w
    cdef double d[6]
    cdef double x[6]
    cdef double C[36]
    cdef double chi2 = 0.0
    cdef bint ok
    with nogil:
        for i in range(6):
            d[i] = 0.0
            for j in range(6):
                C[6 * i + j] = 0.0
        for k in range(n):
            w = 1.0 / na if k >= split else -1.0 / nb
            for i in range(6):
                d[i] = d[i] + w * errors[k, i]
                for j in range(6):
                    C[6 * i + j] = C[6 * i + j] + w * w * covs[k, i, j]
        for i in range(6):
            x[i] = d[i]
        ok = lu_solve(C, x, 6, 1)
        for i in range(6):
            chi2 = chi2 + d[i] * x[i]
    return chi2 if ok else float("inf")


def linearise_into(
    const double[:] time_s, double t_s, const double[:, :] deriv, const double[:, :] R,
    const double[:] x, const double[:, :] p_centred, const double[:, :] normals,
    const double[:] offsets, const double[:, :] tangents, const double[:, :] pivots,
    const double[:] sigma_theta_rad,
    double[:, :] q, double[:] r, double[:] s, double[:] lev, double[:, :] J,
):
    """`update.linearise`: every row's receiver at its crossing time (the state's
    polynomial motion from ``t_s``), its residual, a-priori sigma and lever, and its
    Jacobian row over the error state (the formulas of `update`'s module docstring)."""
    cdef Py_ssize_t n = time_s.shape[0], K = deriv.shape[0], k, m, i
    cdef double coeff[MAX_ORDER]
    cdef double step[6]
    cdef double u[3]
    cdef double pu[3]
    cdef double ppu[3]
    cdef double arm[3]
    cdef double g[3]
    cdef double pg[3]
    cdef double ppg[3]
    cdef double rate[6]
    cdef double nk[3]
    cdef double tau, acc, a2, a, c1, c2
    if K > MAX_ORDER:
        raise ValueError(f"at most {MAX_ORDER} derivative levels, not {K}")
    with nogil:
        for k in range(n):
            tau = time_s[k] - t_s
            acc = 1.0
            for m in range(K):
                acc = acc * tau / (m + 1)  # tau^(m+1) / (m+1)!
                coeff[m] = acc
            for i in range(6):
                acc = 0.0
                for m in range(K):
                    acc = acc + coeff[m] * deriv[m, i]
                step[i] = acc
            # Rodrigues coefficients of phi = step[:3] (the series below 1e-4 rad).
            a2 = step[0] * step[0] + step[1] * step[1] + step[2] * step[2]
            a = sqrt(a2)
            if a < 1e-4:
                c1 = 1.0 - a2 / 6.0
                c2 = 0.5 - a2 / 24.0
            else:
                c1 = sin(a) / a
                c2 = (1.0 - cos(a)) / a2
            for i in range(3):
                u[i] = R[i, 0] * p_centred[k, 0] + R[i, 1] * p_centred[k, 1] + R[i, 2] * p_centred[k, 2]
            _cross(step, u, pu)
            _cross(step, pu, ppu)
            for i in range(3):
                arm[i] = u[i] + c1 * pu[i] + c2 * ppu[i]  # Exp(phi) R (p - c)
                q[k, i] = arm[i] + x[i] + step[3 + i]
            r[k] = normals[k, 0] * q[k, 0] + normals[k, 1] * q[k, 1] + normals[k, 2] * q[k, 2] + offsets[k]
            lev[k] = (
                tangents[k, 0] * (q[k, 0] - pivots[k, 0]) + tangents[k, 1] * (q[k, 1] - pivots[k, 1])
                + tangents[k, 2] * (q[k, 2] - pivots[k, 2])
            )
            s[k] = sigma_theta_rad[k] * fabs(lev[k])
            for i in range(3):
                nk[i] = normals[k, i]
            _cross(arm, nk, g)
            _cross(step, g, pg)
            _cross(step, pg, ppg)
            for i in range(3):
                J[k, i] = g[i] - c1 * pg[i] + c2 * ppg[i]  # Exp(phi)^T g
                J[k, 3 + i] = normals[k, i]
                rate[i] = g[i] - 0.5 * pg[i]  # J_l(phi)^T g to first order
                rate[3 + i] = normals[k, i]
            for m in range(K):
                for i in range(6):
                    J[k, 6 + 6 * m + i] = coeff[m] * rate[i]


cdef inline void _cross(const double* a, const double* b, double* out) noexcept nogil:
    out[0] = a[1] * b[2] - a[2] * b[1]
    out[1] = a[2] * b[0] - a[0] * b[2]
    out[2] = a[0] * b[1] - a[1] * b[0]


def rotation_vector(const double[:, :] R):
    """The rotation vector of R (angle below pi), as a 3-tuple (`state.log_so3`)."""
    cdef double Rc[9]
    cdef double w[3]
    cdef Py_ssize_t i, j
    for i in range(3):
        for j in range(3):
            Rc[3 * i + j] = R[i, j]
    log_so3(Rc, w)
    return w[0], w[1], w[2]
