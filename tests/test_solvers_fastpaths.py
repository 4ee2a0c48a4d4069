"""The all-planes shortcuts give what the full procedure gives.

Two shortcuts exist for speed (docs/solvers.md): the cold start from located
receivers (no multi-start when the gate allows one root only) and the robust
mode's plain fit on clean data (no IRLS when no crossing is suspect), and, when a
crossing is suspect without a prior, IRLS started from the located fit instead of
the seeds' multi-start. Each is
switched off here by its constant and the answers compared over clean data,
near-threshold outliers and gross ones, with and without a prior.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from tests.exact_crossings import exact_planes, full_visibility
from tests.seed_setup import load_seed_setup, seed_pose
from wmps_acq.solvers import PoseSolution, all_planes, solve_pose
from wmps_acq.solvers.robust import irls
from wmps_acq.solvers.seeds import seed_poses

SETUP = load_seed_setup()
R_TRUE, T_TRUE = seed_pose()
POINTS = SETUP.receivers_obj_mm @ R_TRUE.T + T_TRUE
SIGMA = np.radians(2.0 / 3600.0)
VIS = full_visibility(6, [1, 2])  # 24 planes, every receiver located


def solve_both(
    monkeypatch: pytest.MonkeyPatch, outlier_sigmas: float, seed: int, use_prior: bool
) -> tuple[object, object]:
    rng = np.random.default_rng(seed)
    noise = rng.normal(0.0, SIGMA, len(VIS))
    noise[rng.integers(len(VIS))] += outlier_sigmas * SIGMA
    planes = exact_planes(SETUP.array, POINTS, VIS, sigma_theta_rad=SIGMA, theta_noise_rad=noise)
    prior = solve_pose(exact_planes(SETUP.array, POINTS, VIS), SETUP.receivers_obj_mm)
    assert isinstance(prior, PoseSolution)
    kwargs = {"prior": prior if use_prior else None, "robust": True}
    fast = solve_pose(planes, SETUP.receivers_obj_mm, **kwargs)  # type: ignore[arg-type]
    with monkeypatch.context() as m:
        m.setattr(all_planes, "UNIQUE_REACH", 0.0)
        m.setattr(all_planes, "CLEAN_MARGIN_SIGMA", np.inf)
        full = solve_pose(planes, SETUP.receivers_obj_mm, **kwargs)  # type: ignore[arg-type]
    return fast, full


@pytest.mark.parametrize("use_prior", [False, True])
@pytest.mark.parametrize("outlier_sigmas", [0.0, 4.0, 6.0, 8.0, 30.0, 3600.0])
def test_shortcuts_give_the_full_procedures_answer(
    monkeypatch: pytest.MonkeyPatch, outlier_sigmas: float, use_prior: bool
) -> None:
    for seed in range(4):
        fast, full = solve_both(monkeypatch, outlier_sigmas, seed, use_prior)
        assert type(fast) is type(full)
        if not isinstance(fast, PoseSolution):
            continue
        assert isinstance(full, PoseSolution)
        assert fast.outliers.tolist() == full.outliers.tolist()
        assert fast.plane_rows.tolist() == full.plane_rows.tolist()
        dR = Rotation.from_matrix(fast.R_obj2glob @ full.R_obj2glob.T).magnitude()
        assert dR < 1e-9
        np.testing.assert_allclose(fast.T_obj2glob_mm, full.T_obj2glob_mm, rtol=0, atol=1e-6)
        np.testing.assert_allclose(fast.covariance, full.covariance, rtol=1e-6, atol=0)


def test_located_cold_start_needs_precise_points(monkeypatch: pytest.MonkeyPatch) -> None:
    """With the reach bound at zero no located start is trusted: the multi-start answers."""
    planes = exact_planes(SETUP.array, POINTS, VIS, sigma_theta_rad=SIGMA)
    calls: list[int] = []
    multi = all_planes._multi_start

    def counted(problem: object) -> object:
        calls.append(1)
        return multi(problem)  # type: ignore[arg-type]

    monkeypatch.setattr(all_planes, "_multi_start", counted)
    quick = solve_pose(planes, SETUP.receivers_obj_mm)
    assert isinstance(quick, PoseSolution)
    assert not calls
    monkeypatch.setattr(all_planes, "UNIQUE_REACH", 0.0)
    slow = solve_pose(planes, SETUP.receivers_obj_mm)
    assert isinstance(slow, PoseSolution)
    assert calls == [1]
    np.testing.assert_allclose(quick.T_obj2glob_mm, slow.T_obj2glob_mm, rtol=0, atol=1e-6)


def test_robust_cold_start_begins_irls_from_the_located_fit(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """Without a prior, a located fit that passes the gate but leaves a suspect crossing is
    IRLS's start: the seeds' multi-start (tens of ms) is not run, and the answer is the one
    the multi-start path gives (`test_shortcuts_give_the_full_procedures_answer`)."""
    rng = np.random.default_rng(3)
    noise = rng.normal(0.0, SIGMA, len(VIS))
    noise[5] += 5.5 * SIGMA  # beyond the clean margin, inside the gate
    planes = exact_planes(SETUP.array, POINTS, VIS, sigma_theta_rad=SIGMA, theta_noise_rad=noise)
    seeded: list[int] = []

    def counted(*args: Any, **kwargs: Any) -> Any:
        seeded.append(1)
        return seed_poses(*args, **kwargs)

    monkeypatch.setattr(all_planes, "seed_poses", counted)
    irls_starts: list[int] = []

    def started(*args: Any, **kwargs: Any) -> Any:
        irls_starts.append(1)
        return irls(*args, **kwargs)

    monkeypatch.setattr(all_planes, "irls", started)
    sol = solve_pose(planes, SETUP.receivers_obj_mm, robust=True)
    assert isinstance(sol, PoseSolution)
    assert irls_starts == [1]  # the suspect row sent it down the robust path
    assert not seeded
