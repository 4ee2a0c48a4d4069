"""Crossings that no other crossing checks (Baarda's redundancy numbers, `model.redundancy`).

A crossing with leverage h = 1 (redundancy r = 1 - h = 0) is fitted exactly whatever its
error, so a reflection on it moves the answer unseen while the covariance is that of
clean data. Where reflections are guarded against (always for a point located alone,
robust mode for a pose), an answer whose crossings include one with r below
`MIN_REDUNDANCY` is refused; the truth is the closed-form generator's
(tests/exact_crossings.py) on the seed setup.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from tests.exact_crossings import exact_planes
from tests.seed_setup import PATTERNS, load_seed_setup, seed_pose
from wmps_acq.geometry import PlaneSet
from wmps_acq.solvers import Insufficient, PointSolution, PoseSolution, locate_point, solve_pose
from wmps_acq.solvers.locate import locate_receivers
from wmps_acq.solvers.model import redundancy

SETUP = load_seed_setup()
R_TRUE, T_TRUE = seed_pose()
POINTS = SETUP.receivers_obj_mm @ R_TRUE.T + T_TRUE
SIGMA = np.radians(2.0 / 3600.0)
#: chi2(3 dof) / chi2(6 dof) at 1 - 1e-3: NEES beyond it is 0.1 % of clean answers.
NEES_3, NEES_6 = 16.27, 22.46
PROBE = np.array([[3240.0, 2260.0, 0.0]])
#: A receiver seen by both fans of transmitter 1 and fan 1 of transmitter 2 (row 2), and
#: the same with transmitter 1 seen in a second revolution: 5 rows, row 2 still alone.
THREE = [(0, 1, 1), (0, 1, 2), (0, 2, 1)]
FIVE = [(0, 1, 1), (0, 1, 2), (0, 2, 1), (0, 1, 1), (0, 1, 2)]
FOUR = [(0, 1, 1), (0, 1, 2), (0, 2, 1), (0, 2, 2)]


def _probe(
    visibility: list[tuple[int, int, int]], reflected: int | None, deg: float, seed: int
) -> PlaneSet:
    noise = np.random.default_rng(seed).normal(0.0, SIGMA, len(visibility))
    if reflected is not None:
        noise[reflected] += np.radians(deg)
    return exact_planes(
        SETUP.array, PROBE, visibility, sigma_theta_rad=SIGMA, theta_noise_rad=noise
    )


def _nees_point(sol: PointSolution) -> float:
    e = sol.position_mm - PROBE[0]
    return float(e @ np.linalg.solve(sol.covariance_mm2, e))


def test_redundancy_numbers_sum_to_the_degrees_of_freedom() -> None:
    """r_i = 1 - h_i: the trace of the redundancy matrix is n - u, each in [0, 1]."""
    rng = np.random.default_rng(4)
    J = rng.normal(size=(9, 3)) * rng.uniform(0.1, 10.0, size=(9, 1))
    r = redundancy(J, np.asarray(np.linalg.inv(J.T @ J), dtype=np.float64))
    assert r.sum() == pytest.approx(9 - 3)
    assert np.all((r >= 0.0) & (r <= 1.0))
    # a row alone in fixing a direction (the only one with a third column) has r = 0
    J[:, 2] = 0.0
    J[4, 2] = 1.0
    alone = redundancy(J, np.asarray(np.linalg.inv(J.T @ J), dtype=np.float64))[4]
    assert alone == pytest.approx(0.0, abs=1e-12)


@pytest.mark.parametrize("visibility", [THREE, FIVE], ids=["3 planes", "5 planes"])
@pytest.mark.parametrize("deg", [0.0, 0.02, 1.0])
def test_point_with_an_unchecked_crossing_is_refused(
    visibility: list[tuple[int, int, int]], deg: float
) -> None:
    """The reviewer's reproducer: 2 / 98 mm off at a stated ~0.07 mm (NEES 1.3e3-3.4e6)
    was published; now refused, clean or not (nothing could tell), saying why."""
    sol = locate_point(_probe(visibility, 2, deg, seed=int(deg * 100)))
    assert isinstance(sol, Insufficient), f"published {sol}"
    assert "redundancy" in sol.reason
    # the cold start's and the conventional method's starts are not guarded: a start
    # and the paper's method (its own chi2 gate on the pose) keep every located receiver
    assert 0 in locate_receivers(_probe(visibility, 2, deg, seed=1))


def test_point_whose_crossings_check_each_other_is_published_or_refused_never_wrong() -> None:
    """Both fans of both transmitters: every crossing checked (r > 0.1); clean points are
    published, reflected ones are refused or right."""
    published = 0
    for seed in range(8):
        clean = locate_point(_probe(FOUR, None, 0.0, seed))
        assert isinstance(clean, PointSolution), clean
        assert _nees_point(clean) < NEES_3
        published += 1
        for row in range(4):
            sol = locate_point(_probe(FOUR, row, 0.05, seed))
            if isinstance(sol, PointSolution):
                assert _nees_point(sol) < NEES_3
    assert published == 8


def _prior() -> PoseSolution:
    prior = solve_pose(
        exact_planes(SETUP.array, POINTS, PATTERNS["all_by_both"], sigma_theta_rad=SIGMA),
        SETUP.receivers_obj_mm,
    )
    assert isinstance(prior, PoseSolution)
    return prior


def _nees_pose(sol: PoseSolution) -> float:
    e = np.concatenate(
        [Rotation.from_matrix(sol.R_obj2glob @ R_TRUE.T).as_rotvec(), sol.T_obj2glob_mm - T_TRUE]
    )
    return float(e @ np.linalg.solve(sol.covariance, e))


def test_robust_minimal_pose_is_refused_not_published_wrong() -> None:
    """three_by_one (6 planes, no redundancy) in robust mode from a good prior: a reflection
    of 0.02-0.2 deg was published in 102 of 102 poses, up to 10 mm off at 0.15 mm; now
    refused. Without robust mode (and for the paper's methods) it is solved as before."""
    prior = _prior()
    vis = PATTERNS["three_by_one"]
    rng = np.random.default_rng(1)
    for row in range(len(vis)):
        noise = rng.normal(0.0, SIGMA, len(vis))
        noise[row] += np.radians(0.05)
        planes = exact_planes(
            SETUP.array, POINTS, vis, sigma_theta_rad=SIGMA, theta_noise_rad=noise
        )
        sol = solve_pose(planes, SETUP.receivers_obj_mm, prior=prior, robust=True)
        assert isinstance(sol, Insufficient), f"row {row}: NEES {_nees_pose(sol):.3g}"
        assert "redundancy" in sol.reason
    clean = exact_planes(SETUP.array, POINTS, vis, sigma_theta_rad=SIGMA)
    assert isinstance(solve_pose(clean, SETUP.receivers_obj_mm, prior=prior), PoseSolution)


def test_robust_low_redundancy_pose_is_never_published_wrong() -> None:
    """four_by_one (8 planes, two with r = 0.012 and 0.093 at this pose): a 0.02-0.2 deg
    reflection gave 48 of 128 published poses beyond NEES 22.46 (9.3 mm off at 0.11 mm,
    the wrong row flagged); now none. Cycles whose every crossing is checked (12 planes,
    the paper's occlusion case: r >= 0.24) are still published by robust mode."""
    prior = _prior()
    rng = np.random.default_rng(2)
    checked = PATTERNS["paper_occlusion"]
    noise = rng.normal(0.0, SIGMA, len(checked))
    noise[3] += np.radians(0.05)
    sol = solve_pose(
        exact_planes(SETUP.array, POINTS, checked, sigma_theta_rad=SIGMA, theta_noise_rad=noise),
        SETUP.receivers_obj_mm, prior=prior, robust=True,
    )  # fmt: skip
    assert isinstance(sol, PoseSolution), sol
    assert sol.outliers.tolist() == [3]
    assert _nees_pose(sol) < NEES_6
    vis = PATTERNS["four_by_one"]
    for trial in range(16):
        row = trial % len(vis)
        noise = rng.normal(0.0, SIGMA, len(vis))
        noise[row] += np.radians(rng.uniform(0.02, 0.2)) * rng.choice([-1.0, 1.0])
        planes = exact_planes(
            SETUP.array, POINTS, vis, sigma_theta_rad=SIGMA, theta_noise_rad=noise
        )
        sol = solve_pose(planes, SETUP.receivers_obj_mm, prior=prior, robust=True)
        if isinstance(sol, PoseSolution):
            assert _nees_pose(sol) < NEES_6, f"row {row}: outliers {sol.outliers.tolist()}"


def test_redundancy_under_shared_revolution_noise_is_the_dense_formula() -> None:
    """Where a revolution's noise is shared, a whitened row mixes its revolution's and its
    leverage is no crossing's own: ``r_i = sigma_i^2 [C^-1 Q_e C^-1]_ii`` from the dense
    covariance (`reference.dense_covariance`), here 0.04 for a crossing whose leverage
    said 0.009 (10 ppm period jitter, both fans of both transmitters)."""
    import dataclasses

    from tests.exact_crossings import exact_angles
    from wmps_acq.revolution_noise import RevolutionJitter, row_noise
    from wmps_acq.solvers.model import lever, sigma_mm
    from wmps_acq.solvers.reference import dense_covariance

    vis = PATTERNS["all_by_both"]
    theta = exact_angles(SETUP.array, POINTS, vis)
    tx = np.array([t for _, t, _ in vis])
    shared = 1e-5 * theta
    planes = exact_planes(SETUP.array, POINTS, vis, sigma_theta_rad=SIGMA)
    planes = dataclasses.replace(
        planes, sigma_theta_rad=np.hypot(SIGMA, shared),
        jitter=RevolutionJitter((tx - 1).astype(np.int64), shared, np.full(len(vis), SIGMA)),
    ).select(np.flatnonzero(planes.receiver == 0))  # fmt: skip
    assert planes.jitter is not None
    q = np.repeat(POINTS[:1], len(planes), axis=0)
    lev, s = lever(planes, q), sigma_mm(planes, q)
    Jw = row_noise(planes.jitter, lev, s).jacobian(planes.normals)
    cov = np.asarray(np.linalg.inv(Jw.T @ Jw), dtype=np.float64)
    C = dense_covariance(planes.jitter, lev, s)
    Ci = np.linalg.inv(C)
    Qe = C - planes.normals @ cov @ planes.normals.T
    dense = np.asarray(s * s * np.diag(Ci @ Qe @ Ci), dtype=np.float64)
    np.testing.assert_allclose(redundancy(Jw, cov, planes.jitter), dense, rtol=1e-9, atol=1e-12)
    refused = locate_point(planes)
    assert isinstance(refused, Insufficient)
    assert "redundancy" in refused.reason, refused.reason  # refused as unchecked


def test_a_caller_with_its_own_check_takes_the_unchecked_pose() -> None:
    """Robust mode's refusal of a minimal cycle (`UncheckedPose`) carries the pose, for a
    caller that confirms it by other means (a track's start, `Tracker._start`): the true
    pose within its covariance, on all six rows."""
    from wmps_acq.solvers.all_planes import solve_all_planes
    from wmps_acq.solvers.result import UncheckedPose

    vis = PATTERNS["three_by_one"]
    noise = np.random.default_rng(3).normal(0.0, SIGMA, len(vis))
    planes = exact_planes(
        SETUP.array, POINTS, vis, sigma_theta_rad=SIGMA, theta_noise_rad=noise
    )
    sol = solve_all_planes(planes, SETUP.receivers_obj_mm, prior=_prior(), robust=True)
    assert isinstance(sol, UncheckedPose), sol
    assert "redundancy" in sol.reason
    assert sol.solution.plane_rows.tolist() == list(range(len(vis)))
    assert _nees_pose(sol.solution) < NEES_6
