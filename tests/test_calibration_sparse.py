"""The bundle adjustment's reduced linear algebra against dense least squares."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp

from wmps_acq.calibration.sparse import held_response, leading_covariance
from wmps_acq.errors import CalibrationError

#: Leading parameters estimated, held ones, then points (the layout of the adjustment).
ESTIMATED, HELD, POINTS = 4, 3, 12


def _jacobian(seed: int) -> np.ndarray:
    """A dense Jacobian whose columns differ by ~1e5 in scale (rotations per rad beside
    points per mm), with the second held parameter observed by no residual."""
    rng = np.random.default_rng(seed)
    J = rng.normal(size=(60, ESTIMATED + HELD + POINTS))
    J[:, :ESTIMATED] *= 1e5
    J[:, ESTIMATED + 1] = 0.0
    return J


def test_the_held_response_is_the_dense_least_squares_one() -> None:
    """``d x_e / d x_h`` with the points re-estimated: minus the least-squares solution of
    the estimated and point columns against the held ones, in the parameters' units; a
    held parameter no residual sees is absorbed by nothing."""
    J = _jacobian(1)
    held = slice(ESTIMATED, ESTIMATED + HELD)
    others = np.delete(J, np.arange(ESTIMATED, ESTIMATED + HELD), axis=1)
    dense = -np.linalg.lstsq(others, J[:, held], rcond=None)[0][:ESTIMATED]
    response = held_response(sp.csr_matrix(J), ESTIMATED, ESTIMATED + HELD)
    assert response.shape == (ESTIMATED, HELD)
    np.testing.assert_allclose(response, dense, rtol=1e-8, atol=1e-12 * np.abs(dense).max())
    assert not response[:, 1].any()


def test_the_leading_covariance_is_the_dense_inverse_and_refuses_an_unobserved_one() -> None:
    J = _jacobian(2)
    J[:, ESTIMATED + 1] = np.random.default_rng(3).normal(size=60)  # every column seen
    n_fixed = ESTIMATED + HELD
    dense = np.linalg.inv(J.T @ J)[:n_fixed, :n_fixed]
    roots = np.sqrt(np.diag(dense))
    covariance = leading_covariance(sp.csr_matrix(J), n_fixed)
    np.testing.assert_allclose(covariance / np.outer(roots, roots),
                               dense / np.outer(roots, roots), atol=1e-9)  # fmt: skip
    with pytest.raises(CalibrationError, match="not observed"):
        leading_covariance(sp.csr_matrix(_jacobian(2)), n_fixed)
