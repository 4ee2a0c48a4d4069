"""Sparse least-squares linear algebra of the bundle adjustment: building the Jacobian
from row blocks, and the covariance of the leading parameters with the rest eliminated."""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from scipy.linalg import cho_factor, cho_solve
from scipy.sparse.linalg import splu

from wmps_acq.errors import CalibrationError
from wmps_acq.geometry import FloatArray, IntArray


def assemble_blocks(
    blocks: list[tuple[IntArray, IntArray, FloatArray]], n_rows: int, n_cols: int
) -> sp.csr_matrix:
    """Sparse matrix from row-wise dense blocks starting at column ``start`` (-1: absent)."""
    rr, cc, vv = [], [], []
    for rows, start, vals in blocks:
        keep = start >= 0
        width = vals.shape[1]
        rr.append(np.repeat(rows[keep], width))
        cc.append((start[keep][:, None] + np.arange(width)).ravel())
        vv.append(vals[keep].ravel())
    return sp.csr_matrix(
        (np.concatenate(vv), (np.concatenate(rr), np.concatenate(cc))), shape=(n_rows, n_cols)
    )


def leading_covariance(J: sp.csr_matrix, n_fixed: int) -> FloatArray:
    """Covariance of the first ``n_fixed`` parameters (transmitters, intrinsics) from
    ``(J^T J)^-1``, the points eliminated by the Schur complement (`_reduced`)."""
    reduced, col = _reduced(J, n_fixed)
    try:
        factor = cho_factor(reduced)
    except np.linalg.LinAlgError as exc:
        raise _singular() from exc
    cov: FloatArray = cho_solve(factor, np.eye(n_fixed)) / np.outer(col[:n_fixed], col[:n_fixed])
    return cov


def held_response(J: sp.csr_matrix, n_estimated: int, n_fixed: int) -> FloatArray:
    """``d x_e / d x_h`` (n_estimated, n_fixed - n_estimated): how the estimate of the first
    ``n_estimated`` parameters (and the points) absorbs an error of parameters
    ``n_estimated..n_fixed`` held at their values, ``J`` the Jacobian of all of them
    (``-H_ee^-1 H_eh`` of the reduced normal matrix, in the parameters' own units). A
    held parameter no residual depends on (an n2 with no z component: delta_d does
    nothing) is absorbed by nothing."""
    reduced, col = _reduced(J, n_fixed, held=slice(n_estimated, n_fixed))
    e = slice(0, n_estimated)
    h = slice(n_estimated, n_fixed)
    try:
        scaled = -cho_solve(cho_factor(reduced[e, e]), reduced[e, h])
    except np.linalg.LinAlgError as exc:
        raise _singular() from exc
    out: FloatArray = scaled * col[h][None, :] / col[e][:, None]
    return out


def _singular() -> CalibrationError:
    return CalibrationError(
        "the normal matrix is singular: the session does not determine every parameter "
        "(too few views of some points, or intrinsics that the data cannot separate)"
    )


def _reduced(
    J: sp.csr_matrix, n_fixed: int, held: slice = slice(0, 0)
) -> tuple[FloatArray, FloatArray]:
    """The normal matrix of the first ``n_fixed`` parameters with the points eliminated,
    and the columns' scales it is in.

    With ``N = [[A, B], [B^T, C]]`` (C: the points, block diagonal but for the bar
    pairs, factorised sparse) it is ``A - B C^-1 B^T``: memory and time grow linearly
    with the bar positions. Columns are equilibrated first: rotations (per rad) and
    points (per mm) differ by ~1e5 in scale. Parameters in ``held`` may be unobserved
    (their rows and columns are then zero).
    """
    col = np.sqrt(np.asarray(J.multiply(J).sum(axis=0)).ravel())
    col[held] = np.where(col[held] == 0.0, 1.0, col[held])
    if np.any(col == 0.0):
        raise CalibrationError("a parameter is not observed by any residual")
    Js = J @ sp.diags(1.0 / col)
    N = sp.csc_matrix(Js.T @ Js)
    A = N[:n_fixed, :n_fixed].toarray()
    B = N[:n_fixed, n_fixed:].toarray()
    try:
        C_inv_Bt = splu(sp.csc_matrix(N[n_fixed:, n_fixed:])).solve(B.T.copy())
    except RuntimeError as exc:
        raise _singular() from exc
    reduced: FloatArray = A - B @ C_inv_Bt
    return reduced, col
