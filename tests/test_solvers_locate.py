"""Point location (the wMPS principle) and Horn's absolute orientation."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from tests.exact_crossings import exact_planes
from tests.seed_setup import PATTERNS, TARGET_CENTRE_MM, load_seed_setup, seed_pose
from wmps_acq.solvers import Insufficient, PointSolution, PoseSolution, locate_point, solve_pose
from wmps_acq.solvers.horn import horn

SETUP = load_seed_setup()
SIGMA = np.radians(2.0 / 3600.0)
POINT = TARGET_CENTRE_MM[None, :] + np.array([[120.0, -340.0, 455.0]])


def test_point_from_four_planes_and_three_planes() -> None:
    """Three planes fix a point with no check of any of them (redundancy 0): refused by
    default (tests/test_solvers_redundancy.py), located where the caller checks."""
    three = [(0, 1, 1), (0, 1, 2), (0, 2, 2)]
    refused = locate_point(exact_planes(SETUP.array, POINT, three))
    assert isinstance(refused, Insufficient)
    assert "redundancy 0" in refused.reason
    for vis in ([(0, 1, 1), (0, 1, 2), (0, 2, 1), (0, 2, 2)], three):
        sol = locate_point(
            exact_planes(SETUP.array, POINT, vis, time_s=2.5), min_redundancy=0.0
        )
        assert isinstance(sol, PointSolution)
        assert np.linalg.norm(sol.position_mm - POINT[0]) < 1e-8
        assert sol.n_planes == len(vis)
        assert sol.t_s == 2.5
        assert np.all(sol.std_mm > 0)


def test_point_covariance_matches_monte_carlo() -> None:
    rng = np.random.default_rng(11)
    vis = [(0, 1, 1), (0, 1, 2), (0, 2, 1), (0, 2, 2)]
    errs, covs = [], []
    for _ in range(400):
        sol = locate_point(
            exact_planes(
                SETUP.array,
                POINT,
                vis,
                sigma_theta_rad=SIGMA,
                theta_noise_rad=rng.normal(0.0, SIGMA, 4),
            )
        )
        assert isinstance(sol, PointSolution)
        errs.append(sol.position_mm - POINT[0])
        covs.append(sol.covariance_mm2)
    ratio = np.sqrt(np.mean(np.square(errs), axis=0) / np.diag(np.mean(covs, axis=0)))
    assert np.all((ratio > 0.85) & (ratio < 1.15)), ratio


def test_two_planes_of_one_transmitter_do_not_fix_a_point() -> None:
    sol = locate_point(exact_planes(SETUP.array, POINT, [(0, 1, 1), (0, 1, 2)]))
    assert isinstance(sol, Insufficient)
    assert "3" in sol.reason
    # the same two planes twice (two revolutions): four rows, still one line
    again = exact_planes(SETUP.array, POINT, [(0, 1, 1), (0, 1, 2), (0, 1, 1), (0, 1, 2)])
    sol = locate_point(again)
    assert isinstance(sol, Insufficient)
    assert "line" in sol.reason


def test_noisy_planes_of_one_transmitter_over_two_revolutions_do_not_fix_a_point() -> None:
    """Their noise gives the four rows a third direction that passes the condition test:
    such a "point" lay ~3.9 m off in 192 of 200 draws, and a conventional pose with it
    metres off (a faster transmitter's two revolutions in one cycle)."""
    rng = np.random.default_rng(12)
    vis = [(0, 1, 1), (0, 1, 2), (0, 1, 1), (0, 1, 2)]
    for _ in range(50):
        noise = rng.normal(0.0, SIGMA, 4)
        planes = exact_planes(SETUP.array, POINT, vis, sigma_theta_rad=SIGMA, theta_noise_rad=noise)
        sol = locate_point(planes)
        assert isinstance(sol, Insufficient)
        assert "transmitter 1" in sol.reason


def test_the_conventional_pose_leaves_out_a_receiver_seen_by_one_transmitter_only() -> None:
    """Five receivers seen by both transmitters, the sixth by transmitter 1 in two
    revolutions: the pose is the five's, within its own few sigma of the truth."""
    R_true, T_true = seed_pose()
    points = SETUP.receivers_obj_mm @ R_true.T + T_true
    vis = [v for v in PATTERNS["all_by_both"] if v[0] != 5] + [(5, 1, 1), (5, 1, 2)] * 2
    rng = np.random.default_rng(13)
    for _ in range(20):
        noise = rng.normal(0.0, SIGMA, len(vis))
        planes = exact_planes(
            SETUP.array, points, vis, sigma_theta_rad=SIGMA, theta_noise_rad=noise
        )
        sol = solve_pose(planes, SETUP.receivers_obj_mm, method="conventional")
        assert isinstance(sol, PoseSolution)
        assert sol.receivers_used == (0, 1, 2, 3, 4)
        error = sol.T_obj2glob_mm - T_true
        assert float(error @ np.linalg.solve(sol.covariance[3:, 3:], error)) < 30.0


def test_planes_of_several_receivers_are_refused() -> None:
    points = np.vstack([POINT, POINT + 100.0])
    vis = [(0, 1, 1), (0, 1, 2), (1, 2, 1), (1, 2, 2)]
    sol = locate_point(exact_planes(SETUP.array, points, vis))
    assert isinstance(sol, Insufficient)
    assert "several receivers" in sol.reason


@pytest.mark.parametrize("name", ["normals", "offsets"])
def test_a_non_finite_plane_is_refused_not_raised(name: str) -> None:
    """A NaN in any plane's normal or offset (either array alone) is an Insufficient;
    let through, the least-squares fit raised LinAlgError (a solver fault per cycle)."""
    planes = exact_planes(SETUP.array, POINT, [(0, 1, 1), (0, 1, 2), (0, 2, 1), (0, 2, 2)])
    for row in range(len(planes)):
        values = getattr(planes, name).copy()
        values[row] = np.nan
        sol = locate_point(dataclasses.replace(planes, **{name: values}), min_redundancy=0.0)
        assert isinstance(sol, Insufficient)
        assert sol.reason == "non-finite plane coefficients"


def test_horn_recovers_a_known_transform_with_weights() -> None:
    rng = np.random.default_rng(12)
    R = Rotation.random(random_state=rng).as_matrix()
    T = np.array([1000.0, -2000.0, 300.0])
    p = rng.uniform(-300, 300, (5, 3))
    R_est, T_est = horn(p, p @ R.T + T, rng.uniform(0.5, 2.0, 5))
    np.testing.assert_allclose(R_est, R, atol=1e-12)
    np.testing.assert_allclose(T_est, T, atol=1e-9)
    x = p @ R.T + T
    x[0] += 50.0  # a point with ~zero weight cannot move the answer
    R_w, T_w = horn(p, x, np.array([1e-12, 1, 1, 1, 1]))
    np.testing.assert_allclose(R_w, R, atol=1e-9)
    np.testing.assert_allclose(T_w, T, atol=1e-6)


def test_a_reflected_crossing_is_never_absorbed_into_the_point() -> None:
    """A 0.5 degree reflection among two revolutions of two transmitters.

    On a plane seen in both revolutions the reflection is isolated (its twin
    disagrees with it) and dropped. On a plane seen once, the chi2 gate detects
    it but cannot single it out (dropping it or another plane would both fit):
    Insufficient. Never a point pulled off by the reflection.
    """
    rng = np.random.default_rng(5)
    vis = [(0, 1, 1), (0, 1, 2), (0, 2, 1), (0, 2, 2), (0, 1, 1), (0, 2, 2)]  # two revolutions
    noise = rng.normal(0.0, SIGMA, len(vis))
    clean = locate_point(
        exact_planes(SETUP.array, POINT, vis, sigma_theta_rad=SIGMA, theta_noise_rad=noise)
    )
    assert isinstance(clean, PointSolution)
    assert clean.n_planes == 6
    solutions = {}
    for wrong in (0, 2):  # a plane seen in both revolutions, and one seen once
        reflected = noise.copy()
        reflected[wrong] += np.radians(0.5)
        planes = exact_planes(
            SETUP.array, POINT, vis, sigma_theta_rad=SIGMA, theta_noise_rad=reflected
        )
        # also for a caller with a check of its own (no redundancy bound): the gate's
        # verdict, not the redundancy test's (whose refusal speaks of reflections too)
        solutions[wrong] = [locate_point(planes), locate_point(planes, min_redundancy=0.0)]
    for isolated in solutions[0]:
        assert isinstance(isolated, PointSolution)
        assert isolated.n_planes == 5
        assert np.all(np.abs(isolated.position_mm - POINT[0]) < 5 * isolated.std_mm)
    for detected in solutions[2]:
        assert isinstance(detected, Insufficient)
        assert "several planes could be it" in detected.reason
    four = noise[:4].copy()
    four[2] += np.radians(0.5)
    sol = locate_point(
        exact_planes(SETUP.array, POINT, vis[:4], sigma_theta_rad=SIGMA, theta_noise_rad=four)
    )
    assert isinstance(sol, Insufficient)
    assert "reflection" in sol.reason
