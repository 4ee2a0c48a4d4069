"""Horn's closed-form absolute orientation with unit quaternions (JOSA A 4(4) 629, 1987).

Finds the rotation and translation minimising ``sum_i w_i |R p_i + T - x_i|^2``
between object-frame points ``p_i`` and measured global points ``x_i``: the
quaternion is the eigenvector of the largest eigenvalue of Horn's symmetric 4x4
matrix built from the weighted cross-covariance. `horn_sensitivity` is that
estimator's first-order response to the measured points.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from wmps_acq.geometry import FloatArray
from wmps_acq.so3 import skew


def horn(
    p_obj: FloatArray, x_glob: FloatArray, weights: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """Weighted absolute orientation: ``(R_obj2glob, T_obj2glob)`` from M >= 3 point pairs."""
    w = weights / np.sum(weights)
    p_bar, x_bar = w @ p_obj, w @ x_glob
    S = ((p_obj - p_bar) * w[:, None]).T @ (x_glob - x_bar)  # S[a, b] = sum w p_a x_b
    (sxx, sxy, sxz), (syx, syy, syz), (szx, szy, szz) = S
    N = np.array(
        [
            [sxx + syy + szz, syz - szy, szx - sxz, sxy - syx],
            [syz - szy, sxx - syy - szz, sxy + syx, szx + sxz],
            [szx - sxz, sxy + syx, -sxx + syy - szz, syz + szy],
            [sxy - syx, szx + sxz, syz + szy, -sxx - syy + szz],
        ]
    )
    q_wxyz = np.linalg.eigh(N)[1][:, -1]
    R: FloatArray = Rotation.from_quat(q_wxyz, scalar_first=True).as_matrix()
    T: FloatArray = x_bar - R @ p_bar
    return R, T


def horn_sensitivity(
    R: FloatArray, T: FloatArray, p_obj: FloatArray, weights: FloatArray
) -> FloatArray:
    """``d pose / d x`` (6, 3M) of Horn's estimate to the stacked measured global points,
    in the contract's parametrisation (rotation ``w``, then position).

    First order about the centroid c of the points at the pose: ``H^-1 G^T`` with ``G``
    the stacked ``w_i J_i``, ``J_i = [-[q_i - c]x, I]``, then ``dT = dt + [c - T]x w``.
    A points' covariance C gives the pose's as ``K C K^T``.
    """
    q = p_obj @ R.T + T
    c = (weights @ q) / np.sum(weights)
    J = np.concatenate([-skew(q - c), np.broadcast_to(np.eye(3), (len(q), 3, 3))], axis=-1)
    weighed = J * weights[:, None, None]
    H = np.einsum("mki,mkj->ij", weighed, J)
    centred = np.linalg.solve(H, weighed.reshape(-1, 6).T)
    to_contract = np.eye(6)
    to_contract[3:, :3] = skew(c - T)
    out: FloatArray = to_contract @ centred
    return out
