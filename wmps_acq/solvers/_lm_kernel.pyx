# cython: language_level=3, boundscheck=False, wraparound=False, cdivision=True, initializedcheck=False
"""The one-start Levenberg-Marquardt fit of `lm.refine`, compiled.

The same iteration as `lm._refine_batch` for one start (the same model, step,
damping, acceptance and stopping rules; see lm.py for why each is what it is),
in C loops over the rows: on the hot path a still cycle's fit is ~100 rows and
2-3 iterations, where numpy's per-call overhead, not the arithmetic, took the
time (140 us per call in numpy, ~15 us here). `fit_one` also weighs the rows
a priori and leaves the weighted system at its end point; `refine_one` takes
given weights (robust IRLS's); `weighted_system` is that system at any pose.

Rows are weighed as `revolution_noise.RowNoise` says: ``W S r`` with the row
scaling ``scale`` (N,) and ``W = I - beta v v^T`` per revolution, given per row
as its revolution's label, ``v`` and ``beta v``; rows weighed independently pass
v = 0.
"""

from libc.math cimport fabs, sqrt

from wmps_acq._small_linalg cimport exp_so3, gram6, lu_solve

cdef void _evaluate(
    const double[:, :] p, const double[:, :] normals, const double[:] offsets,
    const double[:, :] tangents, const double[:] tangent_offsets,
    const double* R, const double* T,
    double[:, :] q, double[:] r, double[:] lev,
) noexcept nogil:
    """Global points q = R p + T (R row-major), residuals n.q + d and levers t.q - t.o."""
    cdef Py_ssize_t k, i
    for k in range(p.shape[0]):
        for i in range(3):
            q[k, i] = R[3 * i] * p[k, 0] + R[3 * i + 1] * p[k, 1] + R[3 * i + 2] * p[k, 2] + T[i]
        r[k] = normals[k, 0] * q[k, 0] + normals[k, 1] * q[k, 1] + normals[k, 2] * q[k, 2] + offsets[k]
        lev[k] = (
            tangents[k, 0] * q[k, 0] + tangents[k, 1] * q[k, 1] + tangents[k, 2] * q[k, 2]
            + tangent_offsets[k]
        )


cdef void _evaluate_pose(
    const double[:, :] p, const double[:, :] normals, const double[:] offsets,
    const double[:, :] tangents, const double[:] tangent_offsets,
    const double[:, :] R, const double[:] T,
    double[:, :] q, double[:] r, double[:] lev,
) noexcept nogil:
    """`_evaluate` at a pose given as arrays."""
    cdef double Rc[9]
    cdef double Tc[3]
    cdef Py_ssize_t i, j
    for i in range(3):
        Tc[i] = T[i]
        for j in range(3):
            Rc[3 * i + j] = R[i, j]
    _evaluate(p, normals, offsets, tangents, tangent_offsets, Rc, Tc, q, r, lev)


cdef void _whiten(
    double[:] x, const long long[:] revolution, const double[:] v, const double[:] beta_v,
    double[:] y,
) noexcept nogil:
    """``x <- W x`` in place: per revolution g, ``x_k -= (beta v)_k sum_{j in g} v_j x_j``
    (y: scratch of N sums; labels are < N)."""
    cdef Py_ssize_t n = x.shape[0], k
    for k in range(n):
        y[k] = 0.0
    for k in range(n):
        y[revolution[k]] = y[revolution[k]] + v[k] * x[k]
    for k in range(n):
        x[k] = x[k] - beta_v[k] * y[revolution[k]]


cdef double _whitened_chi2(
    const double[:] r, const double[:] scale, const long long[:] revolution,
    const double[:] v, const double[:] beta_v, double[:] x, double[:] y,
) noexcept nogil:
    """Whitened residuals ``x = W S r`` (written to x) and their chi2."""
    cdef Py_ssize_t n = r.shape[0], k
    cdef double chi2 = 0.0
    for k in range(n):
        x[k] = r[k] * scale[k]
    _whiten(x, revolution, v, beta_v, y)
    for k in range(n):
        chi2 = chi2 + x[k] * x[k]
    return chi2


cdef void _normal_equations(
    const double[:, :] q, const double[:, :] normals, const double[:] scale,
    const long long[:] revolution, const double[:] v, const double[:] beta_v,
    const double[:] rw, double[:, :] Jw, double[:] y, double* c, double* H, double* g0,
) noexcept nogil:
    """At the points q: the centroid c, the weighted centred Jacobian Jw (rows
    ``[(q - c) x n, n]``, scaled, then whitened column by column), ``H = Jw^T Jw``
    (row-major) and ``g0 = -Jw^T rw``."""
    cdef Py_ssize_t n = q.shape[0], k, i, j
    cdef double acc
    for i in range(3):
        acc = 0.0
        for k in range(n):
            acc = acc + q[k, i]
        c[i] = acc / n
    for k in range(n):
        Jw[k, 0] = ((q[k, 1] - c[1]) * normals[k, 2] - (q[k, 2] - c[2]) * normals[k, 1]) * scale[k]
        Jw[k, 1] = ((q[k, 2] - c[2]) * normals[k, 0] - (q[k, 0] - c[0]) * normals[k, 2]) * scale[k]
        Jw[k, 2] = ((q[k, 0] - c[0]) * normals[k, 1] - (q[k, 1] - c[1]) * normals[k, 0]) * scale[k]
        Jw[k, 3] = normals[k, 0] * scale[k]
        Jw[k, 4] = normals[k, 1] * scale[k]
        Jw[k, 5] = normals[k, 2] * scale[k]
    for j in range(6):
        _whiten(Jw[:, j], revolution, v, beta_v, y)
    gram6(Jw, H)
    for i in range(6):
        acc = 0.0
        for k in range(n):
            acc = acc + Jw[k, i] * rw[k]
        g0[i] = -acc


cdef struct Outcome:
    double chi2  # with the loop's (fixed) weights, at the end point
    bint converged
    int iterations
    double weight_drift  # max |sigma_end / sigma_start - 1| over the rows
    bint fan_side  # every crossing on its fan's side at the end point


cdef Outcome _lm_loop(
    const double[:, :] p, const double[:, :] normals, const double[:] offsets,
    const double[:, :] tangents, const double[:] tangent_offsets,
    const double[:] scale, const long long[:] revolution, const double[:] v,
    const double[:] beta_v, double[:, :] R, double[:] T, double[:, :] q, double[:] r,
    double[:] lev, double radius_mm, int max_iter, double lambda0, double[:, :] work,
    double step_tol_mm, double rounding_step_mm, double lambda_min, double lambda_max,
) noexcept nogil:
    """The iteration from (R, T), where q, r and lev hold the model already; all updated
    in place to the end point. ``work`` (N, 15): scratch."""
    cdef Py_ssize_t i, j
    cdef int it
    cdef Outcome out
    cdef double lam = lambda0, chi2n, step_mm
    cdef double c[3]
    cdef double Rc[9]
    cdef double Tc[3]
    cdef double Rn[9]
    cdef double Tn[3]
    cdef double E[9]
    cdef double H[36]
    cdef double Hd[36]
    cdef double g0[6]
    cdef double b[6]
    cdef bint fresh = True
    cdef double[:, :] Jw = work[:, 0:6]
    cdef double[:] rw = work[:, 6]
    cdef double[:] rwn = work[:, 7]
    cdef double[:] y = work[:, 8]
    cdef double[:] rn = work[:, 9]
    cdef double[:] levn = work[:, 10]
    cdef double[:, :] qn = work[:, 11:14]
    cdef double[:] lev_start = work[:, 14]
    lev_start[:] = lev
    out.converged = False
    out.iterations = 0
    for i in range(3):
        Tc[i] = T[i]
        for j in range(3):
            Rc[3 * i + j] = R[i, j]
    out.chi2 = _whitened_chi2(r, scale, revolution, v, beta_v, rw, y)
    for it in range(1, max_iter + 1):
        out.iterations = it
        if fresh:  # a rejected step leaves the point, so its normal equations, unchanged
            _normal_equations(q, normals, scale, revolution, v, beta_v, rw, Jw, y, c, H, g0)
            fresh = False
        for i in range(6):
            b[i] = g0[i]
        for i in range(36):
            Hd[i] = H[i]
        for i in range(6):
            Hd[7 * i] = H[7 * i] * (1.0 + lam)
        if not lu_solve(Hd, b, 6, 1):
            break
        step_mm = sqrt(b[0] * b[0] + b[1] * b[1] + b[2] * b[2]) * radius_mm + sqrt(
            b[3] * b[3] + b[4] * b[4] + b[5] * b[5]
        )
        # The move: rotation w about the centroid c, then dt.
        exp_so3(b[0], b[1], b[2], E)
        for i in range(3):
            for j in range(3):
                Rn[3 * i + j] = (
                    E[3 * i] * Rc[j] + E[3 * i + 1] * Rc[3 + j] + E[3 * i + 2] * Rc[6 + j]
                )
            Tn[i] = (
                E[3 * i] * (Tc[0] - c[0]) + E[3 * i + 1] * (Tc[1] - c[1])
                + E[3 * i + 2] * (Tc[2] - c[2]) + c[i] + b[3 + i]
            )
        _evaluate(p, normals, offsets, tangents, tangent_offsets, Rn, Tn, qn, rn, levn)
        chi2n = _whitened_chi2(rn, scale, revolution, v, beta_v, rwn, y)
        if chi2n <= out.chi2 * (1.0 + 1e-12) + 1e-30:
            for i in range(9):
                Rc[i] = Rn[i]
            for i in range(3):
                Tc[i] = Tn[i]
            q[:, :] = qn
            r[:] = rn
            lev[:] = levn
            rw[:] = rwn
            out.chi2 = chi2n
            fresh = True
            lam = max(lam * 0.1, lambda_min)
            if step_mm < step_tol_mm:
                out.converged = True
                break
        elif step_mm < rounding_step_mm:
            out.converged = True
            break
        else:
            lam = min(lam * 10.0, lambda_max)
    for i in range(3):
        T[i] = Tc[i]
        for j in range(3):
            R[i, j] = Rc[3 * i + j]
    # sigma is sigma_theta |lever|: its drift is the levers'
    out.weight_drift = 0.0
    out.fan_side = True
    for i in range(lev.shape[0]):
        out.weight_drift = max(out.weight_drift, fabs(fabs(lev[i]) / fabs(lev_start[i]) - 1.0))
        out.fan_side = out.fan_side and lev[i] < 0.0
    return out


cdef void _apriori_scale(
    const double[:] lev, const double[:] own, bint signed, double[:] scale
) noexcept nogil:
    """The a-priori row scaling at levers lev: ``1 / (own lev)`` where the rows share
    revolution noise (`RevolutionJitter.at`, signed), else ``1 / (sigma |lev|)``."""
    cdef Py_ssize_t k
    for k in range(lev.shape[0]):
        scale[k] = 1.0 / (own[k] * (lev[k] if signed else fabs(lev[k])))


def refine_one(
    const double[:, :] p, const double[:, :] normals, const double[:] offsets,
    const double[:, :] tangents, const double[:] tangent_offsets,
    const double[:] scale, const long long[:] revolution, const double[:] v,
    const double[:] beta_v, double[:, :] R, double[:] T, double[:, :] q, double[:] r,
    double[:] lev, double radius_mm, int max_iter, double lambda0, double[:, :] work,
    double step_tol_mm, double rounding_step_mm, double lambda_min, double lambda_max,
):
    """Refine the pose (R, T) in place with the rows weighed as given (scale, v, beta v);
    q, r and lev receive the model at the end point.

    ``work`` is scratch of shape (N, 15); the stopping and damping limits are `lm`'s.
    Returns ``(chi2, converged, iterations, weight drift (max |sigma_end / sigma_start -
    1|), every crossing on its fan's side)``, chi2 with the fixed weights passed.
    """
    cdef Outcome out
    with nogil:
        _evaluate_pose(p, normals, offsets, tangents, tangent_offsets, R, T, q, r, lev)
        out = _lm_loop(
            p, normals, offsets, tangents, tangent_offsets, scale, revolution, v, beta_v,
            R, T, q, r, lev, radius_mm, max_iter, lambda0, work,
            step_tol_mm, rounding_step_mm, lambda_min, lambda_max,
        )
    return out.chi2, out.converged, out.iterations, out.weight_drift, out.fan_side


def fit_one(
    const double[:, :] p, const double[:, :] normals, const double[:] offsets,
    const double[:, :] tangents, const double[:] tangent_offsets,
    const double[:] own, bint signed, const long long[:] revolution, const double[:] v,
    const double[:] beta_v, double[:, :] R, double[:] T, double[:, :] q, double[:] r,
    double[:] lev, double radius_mm, int max_iter, double lambda0, double[:, :] work,
    double[:] c, double step_tol_mm, double rounding_step_mm, double lambda_min,
    double lambda_max,
):
    """`refine_one` with the a-priori weights, which it computes itself: fixed at the start
    for the iteration (``own``, ``signed``: `_apriori_scale`; v and beta v are
    pose-independent), and at the end point for the weighted system there, which it
    leaves in ``work[:, :6]`` (Jacobian), ``work[:, 6]`` (residuals) and c (centroid).

    ``work``: (N, 16). Returns what `refine_one` does.
    """
    cdef Outcome out
    cdef double[:] scale = work[:, 15]
    with nogil:
        _evaluate_pose(p, normals, offsets, tangents, tangent_offsets, R, T, q, r, lev)
        _apriori_scale(lev, own, signed, scale)
        out = _lm_loop(
            p, normals, offsets, tangents, tangent_offsets, scale, revolution, v, beta_v,
            R, T, q, r, lev, radius_mm, max_iter, lambda0, work[:, 0:15],
            step_tol_mm, rounding_step_mm, lambda_min, lambda_max,
        )
        _apriori_scale(lev, own, signed, scale)
        _weighted_system(q, normals, r, scale, revolution, v, beta_v, work[:, 0:8], &c[0])
    return out.chi2, out.converged, out.iterations, out.weight_drift, out.fan_side


def weighted_system(
    const double[:, :] q, const double[:, :] normals, const double[:] r,
    const double[:] scale, const long long[:] revolution, const double[:] v,
    const double[:] beta_v, double[:, :] work, double[:] c,
):
    """At the points q with residuals r: the weighted centred Jacobian (``work[:, :6]``),
    the weighted residuals (``work[:, 6]``) and the centroid c, as `lm.Rows` defines
    them; ``work`` is scratch of shape (N, 8)."""
    with nogil:
        _weighted_system(q, normals, r, scale, revolution, v, beta_v, work, &c[0])


cdef void _weighted_system(
    const double[:, :] q, const double[:, :] normals, const double[:] r,
    const double[:] scale, const long long[:] revolution, const double[:] v,
    const double[:] beta_v, double[:, :] work, double* c,
) noexcept nogil:
    """`weighted_system`'s work (and `fit_one`'s at its end point)."""
    cdef double H[36]
    cdef double g0[6]
    _whitened_chi2(r, scale, revolution, v, beta_v, work[:, 6], work[:, 7])
    _normal_equations(
        q, normals, scale, revolution, v, beta_v, work[:, 6], work[:, 0:6], work[:, 7], c, H, g0
    )
