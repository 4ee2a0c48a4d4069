"""The vectorised LM hot path against scipy.optimize.least_squares, and honest covariances."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from tests.exact_crossings import exact_planes, noisy_planes
from tests.seed_setup import PATTERNS, fit_near_truth, load_seed_setup, seed_pose
from wmps_acq.revolution_noise import RevolutionJitter
from wmps_acq.solvers import PoseSolution, lm, solve_pose
from wmps_acq.solvers.lm import Rows, refine

SETUP = load_seed_setup()
R_TRUE, T_TRUE = seed_pose()
POINTS = SETUP.receivers_obj_mm @ R_TRUE.T + T_TRUE
SIGMA = np.radians(2.0 / 3600.0)
HOT_PATTERNS = ("all_by_both", "paper_occlusion", "all_by_tx1", "four_by_one")


@pytest.mark.parametrize("pattern", HOT_PATTERNS)
def test_hot_path_matches_least_squares_reference(pattern: str) -> None:
    rng = np.random.default_rng(3)
    vis = PATTERNS[pattern]
    for _ in range(3):
        planes = noisy_planes(SETUP.array, POINTS, vis, SIGMA, rng, noise_factor=5.0)
        R, T, R_ref, T_ref = fit_near_truth(planes, rng)
        # The same weighted problem: agreement far below the 1-sigma (0.01-0.4 mm, >2e-5 rad).
        # four_by_one's 8 planes leave a flat minimum: with scipy 1.17.1 its second draw
        # agrees to 4.3e-7 mm and 3.6e-9 rad (both fits at the same chi2 to 10 digits).
        assert np.linalg.norm(T - T_ref) < 1e-6
        assert Rotation.from_matrix(R @ R_ref.T).magnitude() < 1e-8
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-13)


def test_batched_starts_give_the_same_answer_as_single_ones() -> None:
    planes = exact_planes(
        SETUP.array,
        POINTS,
        PATTERNS["all_by_both"],
        sigma_theta_rad=SIGMA,
        theta_noise_rad=np.random.default_rng(4).normal(0.0, SIGMA, 24),
    )
    rows = Rows(planes, SETUP.receivers_obj_mm[planes.receiver])
    turns = Rotation.from_rotvec([[0.0, 0.0, 0.0], [0.02, 0.0, 0.0], [0.0, -0.03, 0.01]])
    R0 = turns.as_matrix() @ R_TRUE
    T0 = T_TRUE + np.array([[0.0, 0, 0], [3.0, 0, 0], [0, 0, -4.0]])
    batch = refine(rows, R0, T0, radius_mm=250.0)
    for k in range(3):
        one = refine(rows, R0[k : k + 1], T0[k : k + 1], radius_mm=250.0)
        np.testing.assert_allclose(batch.T[k], one.T[0], atol=1e-7)
        np.testing.assert_allclose(batch.R[k], one.R[0], atol=1e-11)
        # sigma is frozen at each start, 3-4 mm apart: the answers agree to << 1 sigma
        np.testing.assert_allclose(batch.T[k], batch.T[0], atol=1e-3)


def _weighed_rows(shared_noise: bool) -> Rows:
    """The seed setup seen by both transmitters, its 24 rows independent or sharing the
    noise of 4 revolutions."""
    rng = np.random.default_rng(5)
    planes = exact_planes(
        SETUP.array, POINTS, PATTERNS["all_by_both"], sigma_theta_rad=SIGMA,
        theta_noise_rad=rng.normal(0.0, SIGMA, 24),
    )
    if shared_noise:
        shared = rng.uniform(0.2, 2.0, 24) * SIGMA
        planes = dataclasses.replace(planes, sigma_theta_rad=np.hypot(SIGMA, shared), jitter=(
            RevolutionJitter(np.repeat(np.arange(4), 6), shared, np.full(24, SIGMA))
        ))  # fmt: skip
    return Rows(planes, SETUP.receivers_obj_mm[planes.receiver])


@pytest.mark.parametrize("shared_noise", [False, True])
def test_compiled_weighted_system_is_the_numpy_one(shared_noise: bool) -> None:
    """The compiled weighted Jacobian and residuals at one pose (`Rows.weighted_jacobian`)
    against the numpy ones (`Rows.jacobian`, `RowWeights.residuals`)."""
    rows = _weighed_rows(shared_noise)
    R, T = Rotation.from_rotvec([0.01, -0.02, 0.005]).as_matrix() @ R_TRUE, T_TRUE + 2.0
    q, r, lev = rows.evaluate(R[None], T[None])
    weights = rows.weights(lev, rows.sigma(lev))
    Jw_ref, c_ref = rows.jacobian(q, weights)
    Jw, c, r_out, z = rows.weighted_jacobian(R, T)
    np.testing.assert_allclose(Jw, Jw_ref[0], rtol=1e-12, atol=1e-9 * np.abs(Jw_ref).max())
    np.testing.assert_allclose(c, c_ref[0], rtol=1e-15)
    np.testing.assert_array_equal(r_out, r[0])
    np.testing.assert_allclose(z, weights.residuals(r)[0], rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("shared_noise", [False, True])
def test_compiled_fit_with_a_priori_weights_is_the_batched_loop(shared_noise: bool) -> None:
    """`refine` of one start with the a-priori weights (the compiled fit, weighing the rows
    itself) against the batched numpy loop from the same start, near and far; and the
    weighted system it leaves at its end point against `Rows.weighted_jacobian` there."""
    rows = _weighed_rows(shared_noise)
    turns = Rotation.from_rotvec([[0.001, 0.0, 0.0], [0.3, -0.2, 0.1]])
    R0 = turns.as_matrix() @ R_TRUE
    T0 = T_TRUE + np.array([[0.5, 0.0, 0.0], [150.0, -80.0, 60.0]])
    batch = refine(rows, R0, T0, radius_mm=250.0)
    for k in range(2):
        one = refine(rows, R0[k : k + 1], T0[k : k + 1], radius_mm=250.0)
        assert one.converged[0]
        assert batch.converged[k]
        np.testing.assert_allclose(one.T[0], batch.T[k], rtol=0, atol=1e-7)
        np.testing.assert_allclose(one.R[0], batch.R[k], rtol=0, atol=1e-10)
        np.testing.assert_allclose(one.chi2[0], batch.chi2[k], rtol=1e-9)
        np.testing.assert_allclose(one.weight_drift[0], batch.weight_drift[k], rtol=1e-6)
        assert one.fan_side_ok[0] == batch.fan_side_ok[k]
        assert one.end_system is not None
        Jw, c, z = one.end_system
        Jw_ref, c_ref, _, z_ref = rows.weighted_jacobian(one.R[0], one.T[0])
        np.testing.assert_allclose(Jw, Jw_ref, rtol=1e-12, atol=1e-12 * np.abs(Jw_ref).max())
        np.testing.assert_allclose(c, c_ref, rtol=1e-15)
        # residuals are differences of ~4 m terms, evaluated twice: equal to ~1e-9 sigma
        np.testing.assert_allclose(z, z_ref, rtol=0, atol=1e-9)


@pytest.mark.parametrize("weighing", ["independent", "shared revolution noise", "raised"])
@pytest.mark.parametrize("max_iter", [1, 2, 50])
@pytest.mark.parametrize("lambda0", [1e-6, 1e-3, 1e2])
def test_single_start_loop_is_the_batched_loop(
    lambda0: float, max_iter: int, weighing: str
) -> None:
    """One start takes the compiled loop; it must take the batched numpy loop's steps for
    that start, to rounding, for starts near and far (the far one has rejected steps),
    stopped early or run to convergence. At convergence a last step of a few 1e-8 mm
    sits on chi2's rounding floor, where rounding alone decides whether it is taken: the
    two may then differ by that step and one iteration. Each way of weighing the rows
    (`revolution_noise`) is passed: independent, whitened by the revolutions, and
    whitened with sigmas raised by robust weights."""
    rows = _weighed_rows(weighing != "independent")
    turns = Rotation.from_rotvec([[0.001, 0.0, 0.0], [0.3, -0.2, 0.1]])
    R0 = turns.as_matrix() @ R_TRUE
    T0 = T_TRUE + np.array([[0.5, 0.0, 0.0], [150.0, -80.0, 60.0]])
    sigma = rows.sigma(rows.evaluate(R0, T0)[2])
    for k in range(2):
        fits = []
        for loop in (lm._refine_one, lm._refine_batch):
            R, T = R0[k : k + 1].copy(), T0[k : k + 1].copy()
            q, r, lev = rows.evaluate(R, T)
            s = sigma[k : k + 1]
            start = lm.Start(rows, R, T, q, r, lev, s, rows.weights(lev, s))
            fits.append(loop(start, 250.0, max_iter, lambda0))
        one, batch = fits
        converged = bool(batch.converged[0])
        assert abs(one.iterations - batch.iterations) <= (1 if converged else 0)
        for name in ("converged", "fan_side_ok"):
            assert np.array_equal(getattr(one, name), getattr(batch, name)), name
        tol_mm = 1e-7 if converged else 1e-9  # (mm, ~4 m from the transmitters)
        np.testing.assert_allclose(one.R, batch.R, rtol=0, atol=tol_mm / 250.0)
        for name in ("T", "q", "r", "lever"):
            np.testing.assert_allclose(getattr(one, name), getattr(batch, name), rtol=0,
                                       atol=tol_mm, err_msg=name)  # fmt: skip
        np.testing.assert_allclose(one.chi2, batch.chi2, rtol=1e-9)
        np.testing.assert_allclose(one.weight_drift, batch.weight_drift, rtol=0, atol=1e-9)

METHOD_PATTERNS = [
    ("all_planes", "all_by_both"),
    ("all_planes", "paper_occlusion"),
    ("all_planes", "all_by_tx1"),
    ("conventional", "all_by_both"),
    ("six_point", "paper_occlusion"),
    ("three_point", "paper_occlusion"),
]


@pytest.mark.parametrize(("method", "pattern"), METHOD_PATTERNS)
def test_covariance_matches_monte_carlo_scatter(method: str, pattern: str) -> None:
    """Honest covariance: the scatter of 300 noisy solutions matches the reported 1-sigma."""
    rng = np.random.default_rng(5)
    vis = PATTERNS[pattern]
    prior = solve_pose(
        exact_planes(SETUP.array, POINTS, vis), SETUP.receivers_obj_mm, method="all_planes"
    )
    assert isinstance(prior, PoseSolution)
    errors, sigmas = [], []
    for _ in range(300):
        planes = noisy_planes(SETUP.array, POINTS, vis, SIGMA, rng)
        sol = solve_pose(planes, SETUP.receivers_obj_mm, method=method, prior=prior)
        assert isinstance(sol, PoseSolution)
        errors.append(
            np.concatenate(
                [
                    Rotation.from_matrix(sol.R_obj2glob @ R_TRUE.T).as_rotvec(),
                    sol.T_obj2glob_mm - T_TRUE,
                ]
            )
        )
        sigmas.append(np.sqrt(np.diag(sol.covariance)))
    rms = np.sqrt(np.mean(np.square(errors), axis=0))
    ratio = rms / np.mean(sigmas, axis=0)
    # 300 samples: the RMS of a Gaussian is known to ~4 %; 0.82..1.18 is > 4 sigma wide.
    assert np.all(ratio > 0.82), ratio
    assert np.all(ratio < 1.18), ratio


def test_reported_sigmas_are_the_covariance_diagonal_in_contract_units() -> None:
    planes = exact_planes(SETUP.array, POINTS, PATTERNS["all_by_both"], sigma_theta_rad=SIGMA)
    sol = solve_pose(planes, SETUP.receivers_obj_mm)
    assert isinstance(sol, PoseSolution)
    np.testing.assert_allclose(sol.std_position_mm, np.sqrt(np.diag(sol.covariance))[3:])
    np.testing.assert_allclose(
        np.radians(sol.std_rotation_deg), np.sqrt(np.diag(sol.covariance))[:3]
    )
    doubled = solve_pose(
        dataclasses.replace(planes, sigma_theta_rad=2 * planes.sigma_theta_rad),
        SETUP.receivers_obj_mm,
    )
    assert isinstance(doubled, PoseSolution)
    np.testing.assert_allclose(doubled.covariance, 4 * sol.covariance, rtol=1e-9)
