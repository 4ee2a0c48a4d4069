"""The compiled covariance and conditioning (`_information_kernel`) against numpy's
textbook formulas: eigenvalues by LAPACK, the inverse, the explicit contract map and the
leverages, on well-conditioned, ill-conditioned and singular systems."""

from __future__ import annotations

import numpy as np
import pytest

from wmps_acq.solvers._information_kernel import worst_deleted_z
from wmps_acq.solvers.model import condition, contract_covariance, information

EPS = np.finfo(float).eps


def reference(Jw: np.ndarray, arm: np.ndarray, radius: float) -> tuple[float, np.ndarray]:
    """(condition, contract covariance) as `model` defines them, by numpy."""
    s = np.array([radius] * 3 + [1.0] * 3)
    H = (Jw.T @ Jw) / np.outer(s, s)
    lam = np.linalg.eigvalsh(H)
    cond = np.inf if lam[0] <= lam[-1] * EPS * 10 else float(np.sqrt(lam[-1] / lam[0]))
    x, y, z = arm
    A = np.eye(6)
    A[3:, :3] = [[0, -z, y], [z, 0, -x], [-y, x, 0]]
    return cond, A @ np.linalg.inv(Jw.T @ Jw) @ A.T


def jacobian(rng: np.random.Generator, n: int, spread: float) -> np.ndarray:
    """Rows whose rotation columns have a lever of ``spread`` (mm) over translations."""
    Jw = rng.normal(size=(n, 6))
    Jw[:, :3] *= spread
    return Jw


@pytest.mark.parametrize("seed", range(20))
def test_covariance_and_condition_match_numpy(seed: int) -> None:
    rng = np.random.default_rng(seed)
    n = int(rng.integers(6, 200))
    radius = float(rng.uniform(10.0, 2000.0))
    Jw = jacobian(rng, n, radius)
    if seed % 4 == 3:  # nearly dependent columns: condition 1e4-1e7
        Jw[:, 5] = Jw[:, 4] + 10.0 ** -rng.uniform(2, 5) * rng.normal(size=n)
    arm = rng.normal(scale=500.0, size=3)
    info = information(Jw, arm, radius)
    cond, cov = reference(Jw, arm, radius)
    # Both form Jw^T Jw: its smallest eigenvalue, and so its inverse, are known to
    # ~eps cond^2 (relative, norm-wise; an element's own relative error is unbounded).
    rel = 100 * EPS * cond**2
    scale = np.abs(cov).max()
    assert info.condition == pytest.approx(cond, rel=rel)
    assert np.abs(info.covariance - cov).max() <= rel * scale
    assert np.abs(info.covariance - info.covariance.T).max() <= rel * scale
    assert condition(Jw.T @ Jw, radius) == pytest.approx(info.condition, rel=rel)
    cov_c = info.covariance_centred
    assert np.allclose(contract_covariance(cov_c, arm), info.covariance, rtol=1e-13, atol=0.0)


def test_a_strided_jacobian_is_read_as_numpy_reads_it() -> None:
    """The fit hands over a column block of a wider work array."""
    rng = np.random.default_rng(7)
    work = rng.normal(size=(50, 16))
    arm = np.array([1.0, -2.0, 3.0])
    a, b = information(work[:, :6], arm, 100.0), information(work[:, :6].copy(), arm, 100.0)
    assert np.array_equal(a.covariance, b.covariance)
    assert a.condition == b.condition


@pytest.mark.parametrize("rank", [0, 3, 5])
def test_singular_systems_are_refused_with_inf(rank: int) -> None:
    rng = np.random.default_rng(rank)
    Jw = rng.normal(size=(30, rank)) @ rng.normal(size=(rank, 6)) if rank else np.zeros((30, 6))
    info = information(Jw, np.zeros(3), 50.0)
    assert info.condition == np.inf
    assert np.isinf(info.covariance).all()
    assert np.isinf(info.covariance_centred).all()
    assert condition(Jw.T @ Jw, 50.0) == np.inf


def test_worst_deleted_z_matches_the_leverage_formula() -> None:
    rng = np.random.default_rng(3)
    Jw = jacobian(rng, 40, 100.0)
    z = rng.normal(size=40)
    cov = np.linalg.inv(Jw.T @ Jw)
    h = np.einsum("ij,jk,ik->i", Jw, cov, Jw)
    assert worst_deleted_z(Jw, z, cov) == pytest.approx(float(np.max(np.abs(z) / (1 - h))))
    z[7] = np.nan
    assert worst_deleted_z(Jw, z, cov) == np.inf


def test_worst_deleted_z_is_inf_for_a_row_without_redundancy() -> None:
    """Six rows fix six parameters: every leverage is 1, no residual says anything."""
    rng = np.random.default_rng(4)
    Jw = jacobian(rng, 6, 10.0)
    assert worst_deleted_z(Jw, rng.normal(size=6), np.linalg.inv(Jw.T @ Jw)) == np.inf
