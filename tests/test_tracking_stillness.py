"""The stillness test: its chi-square against the textbook formula, its verdicts on
poses drawn from a known distribution."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from wmps_acq.tracking._motion_kernel import shift_chi2
from wmps_acq.tracking.stillness import StillnessTest

RNG = np.random.default_rng(17)
SIGMA = np.array([2e-5, 2e-5, 3e-5, 0.01, 0.01, 0.02])  # rad, mm: one still pose's 1-sigma


@pytest.mark.parametrize("split", [1, 4, 9])
def test_shift_chi2_is_the_mahalanobis_distance_of_the_two_means(split: int) -> None:
    errors = RNG.normal(0.0, 1.0, (10, 6)) * SIGMA
    A = RNG.normal(0.0, 1.0, (10, 6, 6)) * SIGMA
    covs = A @ A.transpose(0, 2, 1) + np.diag(SIGMA**2)
    a, b = errors[split:], errors[:split]
    d = a.mean(axis=0) - b.mean(axis=0)
    C = covs[split:].sum(axis=0) / len(a) ** 2 + covs[:split].sum(axis=0) / len(b) ** 2
    assert shift_chi2(errors, covs, split) == pytest.approx(float(d @ np.linalg.solve(C, d)),
                                                             rel=1e-10)  # fmt: skip
    assert shift_chi2(errors, np.zeros_like(covs), split) == np.inf  # singular


def _poses(n: int, drift_sigma_per_cycle: float) -> list[tuple[np.ndarray, np.ndarray]]:
    """n poses of a body at rest (noise SIGMA), or drifting along x by a multiple of the
    position sigma per cycle."""
    out = []
    for k in range(n):
        e = RNG.normal(0.0, 1.0, 6) * SIGMA
        e[3] += drift_sigma_per_cycle * SIGMA[3] * k
        out.append((Rotation.from_rotvec(e[:3]).as_matrix(), np.array([1000.0, 0.0, 0.0]) + e[3:]))
    return out


def test_a_still_body_is_still_and_a_drifting_one_is_not() -> None:
    cov = np.diag(SIGMA**2)
    still_verdicts, drift_verdicts = [], []
    for _ in range(50):
        test = StillnessTest(cycles=10, alpha=1e-5)
        still_verdicts.append([test.add(R, x, cov) for R, x in _poses(10, 0.0)][-1])
        test = StillnessTest(cycles=10, alpha=1e-5)
        drift_verdicts.append([test.add(R, x, cov) for R, x in _poses(10, 2.0)][-1])
    assert all(still_verdicts)  # false alarms at 1e-5 per test: none in 50 windows
    assert not any(drift_verdicts)  # 2 sigma per cycle: halves 10 sigma apart
