"""Outlier crossings (e.g. a reflection): the robust loss keeps the pose and flags the row."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from tests.exact_crossings import exact_planes, full_visibility
from tests.seed_setup import load_seed_setup, seed_pose
from wmps_acq.geometry import FloatArray, PlaneSet
from wmps_acq.solvers import Insufficient, PoseSolution, solve_pose

SETUP = load_seed_setup()
R_TRUE, T_TRUE = seed_pose()
POINTS = SETUP.receivers_obj_mm @ R_TRUE.T + T_TRUE
SIGMA = np.radians(2.0 / 3600.0)
VIS = full_visibility(6, [1, 2])  # 24 planes
OUTLIER_ROW = 13


def noisy(rng: np.random.Generator, outlier_deg: float) -> FloatArray:
    noise = rng.normal(0.0, SIGMA, len(VIS))
    noise[OUTLIER_ROW] += np.radians(outlier_deg)
    return noise


def within_3_sigma(sol: PoseSolution) -> bool:
    err = np.concatenate(
        [Rotation.from_matrix(sol.R_obj2glob @ R_TRUE.T).as_rotvec(), sol.T_obj2glob_mm - T_TRUE]
    )
    return bool(np.all(np.abs(err) <= 3.0 * np.sqrt(np.diag(sol.covariance))))


@pytest.mark.parametrize("use_prior", [False, True])
def test_one_degree_outlier_among_24_is_flagged_and_pose_stays_within_3_sigma(
    use_prior: bool,
) -> None:
    rng = np.random.default_rng(7)
    clean = solve_pose(exact_planes(SETUP.array, POINTS, VIS), SETUP.receivers_obj_mm)
    assert isinstance(clean, PoseSolution)
    for _ in range(5):
        planes = exact_planes(
            SETUP.array, POINTS, VIS, sigma_theta_rad=SIGMA, theta_noise_rad=noisy(rng, 1.0)
        )
        prior = clean if use_prior else None
        plain = solve_pose(planes, SETUP.receivers_obj_mm, prior=prior)
        assert isinstance(plain, Insufficient)  # without the robust loss: refused, not biased
        assert "robust" in plain.reason
        sol = solve_pose(planes, SETUP.receivers_obj_mm, prior=prior, robust=True)
        assert isinstance(sol, PoseSolution)
        assert sol.outliers.tolist() == [OUTLIER_ROW]
        assert OUTLIER_ROW not in sol.plane_rows
        assert sol.n_planes == 23
        assert within_3_sigma(sol)


def test_robust_without_outliers_flags_nothing_and_matches_the_plain_estimate() -> None:
    rng = np.random.default_rng(8)
    planes = exact_planes(
        SETUP.array, POINTS, VIS, sigma_theta_rad=SIGMA, theta_noise_rad=noisy(rng, 0.0)
    )
    plain = solve_pose(planes, SETUP.receivers_obj_mm)
    robust = solve_pose(planes, SETUP.receivers_obj_mm, robust=True)
    assert isinstance(plain, PoseSolution)
    assert isinstance(robust, PoseSolution)
    assert robust.outliers.size == 0
    np.testing.assert_allclose(robust.T_obj2glob_mm, plain.T_obj2glob_mm, atol=1e-6)
    np.testing.assert_allclose(robust.R_obj2glob, plain.R_obj2glob, atol=1e-10)


@pytest.mark.parametrize("loss", ["soft_l1", "cauchy"])
def test_the_robust_cost_is_scipys_and_the_weights_are_its_derivative(loss: str) -> None:
    """The cost that picks the robust fit's start among the seeds is scipy's
    (``least_squares`` reports half of it as ``cost``, here of residuals that do not
    depend on x), and the IRLS weights are its derivative: d cost / d z = 2 z w."""
    from scipy.optimize import least_squares

    from wmps_acq.solvers.robust import loss_weights, robust_cost

    z, scale, h = np.array([3.0, -1.5, 0.2, 40.0]), 3.0, 1e-6
    scipys = least_squares(lambda x: z + 0.0 * x[0], [0.0], loss=loss, f_scale=scale, max_nfev=1)
    assert robust_cost(z, loss, scale) == pytest.approx(2.0 * scipys.cost, rel=1e-12)
    slope = [
        (robust_cost(z + h * e, loss, scale) - robust_cost(z - h * e, loss, scale)) / (2.0 * h)
        for e in np.eye(z.size)
    ]
    np.testing.assert_allclose(slope, 2.0 * z * loss_weights(z, loss, scale), rtol=1e-7)


@pytest.mark.parametrize("loss", ["soft_l1", "cauchy"])
def test_irls_fixed_point_is_the_least_squares_robust_optimum(loss: str) -> None:
    from wmps_acq.solvers.lm import Rows
    from wmps_acq.solvers.model import rms_radius
    from wmps_acq.solvers.reference import reference_fit
    from wmps_acq.solvers.robust import irls

    rng = np.random.default_rng(9)
    planes = exact_planes(SETUP.array, POINTS, VIS, sigma_theta_rad=SIGMA,
                          theta_noise_rad=noisy(rng, 1.0))
    p_rows = SETUP.receivers_obj_mm[planes.receiver]
    radius = rms_radius(SETUP.receivers_obj_mm)
    start_R = Rotation.from_rotvec([0.01, 0.0, -0.01]).as_matrix() @ R_TRUE
    R, T, z = irls(Rows(planes, p_rows), start_R, T_TRUE + 3.0, radius_mm=radius, loss=loss,
                   scale=3.0)
    assert np.abs(z[OUTLIER_ROW]) > 100  # the 1-degree crossing stands out
    R_ref, T_ref = reference_fit(planes, p_rows, R, T, radius_mm=radius, loss=loss, f_scale=3.0)
    assert np.linalg.norm(T_ref - T) < 1e-5
    assert Rotation.from_matrix(R_ref @ R.T).magnitude() < 1e-8


@pytest.mark.parametrize("loss", ["soft_l1", "cauchy"])
def test_irls_stopped_for_sorting_rows_has_the_fixed_points_residuals(
    monkeypatch: pytest.MonkeyPatch, loss: str
) -> None:
    """With ``z_tol`` IRLS stops early (it only has to tell outliers from inliers): every
    residual is then within a few ``z_tol`` of its value at the fixed point, in fewer passes."""
    from wmps_acq.solvers import robust
    from wmps_acq.solvers.lm import Fit, Rows, refine
    from wmps_acq.solvers.model import rms_radius

    passes: list[int] = []

    def counted(*args: Any, **kwargs: Any) -> Fit:
        passes[-1] += 1
        return refine(*args, **kwargs)

    monkeypatch.setattr(robust, "refine", counted)
    rng = np.random.default_rng(10)
    planes = exact_planes(SETUP.array, POINTS, VIS, sigma_theta_rad=SIGMA,
                          theta_noise_rad=noisy(rng, 1.0))
    rows = Rows(planes, SETUP.receivers_obj_mm[planes.receiver])
    radius = rms_radius(SETUP.receivers_obj_mm)
    start_R = Rotation.from_rotvec([0.01, 0.0, -0.01]).as_matrix() @ R_TRUE
    results = []
    for z_tol in (None, 0.01):
        passes.append(0)
        results.append(robust.irls(rows, start_R, T_TRUE + 3.0, radius_mm=radius, loss=loss,
                                   scale=3.0, z_tol=z_tol)[2])
    exact, early = results
    assert np.max(np.abs(early - exact)) < 0.05
    assert passes[1] < passes[0]



#: The target's receivers twice: 6-11 are 0-5 again, crossed where the body stands 50 mm away.
TWICE_OBJ_MM = np.vstack([SETUP.receivers_obj_mm, SETUP.receivers_obj_mm])
TWICE_GLOB_MM = np.vstack([POINTS, POINTS + np.array([40.0, -25.0, 10.0])])


def _two_poses(n_first: int, rng: np.random.Generator) -> PlaneSet:
    """The 24 crossings, the first ``n_first`` of the true pose and the rest of the pose
    50 mm away: two consistent subsets, neither of them outliers of the other."""
    vis = [(r if k < n_first else r + 6, tx, plane) for k, (r, tx, plane) in enumerate(VIS)]
    noise = rng.normal(0.0, SIGMA, len(vis))
    return exact_planes(SETUP.array, TWICE_GLOB_MM, vis, sigma_theta_rad=SIGMA,
                        theta_noise_rad=noise)


@pytest.mark.parametrize("n_first", [10, 12, 16])
def test_a_robust_fit_that_would_reject_most_crossings_is_refused(n_first: int) -> None:
    """From the true pose as prior, IRLS keeps a minority fitting neither pose (10 of 24
    gave a pose ~5 mm off both from 6 rows, with a clean covariance) or the two thirds of
    one pose: beyond a quarter of the crossings rejected is no pose (no reflections)."""
    rng = np.random.default_rng(40 + n_first)
    prior = solve_pose(_two_poses(24, rng), TWICE_OBJ_MM)
    assert isinstance(prior, PoseSolution)
    sol = solve_pose(_two_poses(n_first, rng), TWICE_OBJ_MM, robust=True, prior=prior)
    assert isinstance(sol, Insufficient)
    assert "of 24 crossings" in sol.reason


@pytest.mark.parametrize(("n_first", "prior"), [(20, False), (18, True)])
def test_a_robust_fit_keeps_the_majority_pose(n_first: int, prior: bool) -> None:
    """The crossings of the pose 50 mm away are the outliers, exactly: with 6 of them
    the robust loss's bounded pull took a good row past the threshold too (7 rejected:
    beyond the share allowed, refused); re-sorted at the clean fit it comes back."""
    rng = np.random.default_rng(45)
    start = solve_pose(_two_poses(24, rng), TWICE_OBJ_MM) if prior else None
    assert start is None or isinstance(start, PoseSolution)
    sol = solve_pose(_two_poses(n_first, rng), TWICE_OBJ_MM, robust=True, prior=start)
    assert isinstance(sol, PoseSolution)
    np.testing.assert_array_equal(sol.outliers, np.arange(n_first, 24))
    error = sol.T_obj2glob_mm - T_TRUE
    assert float(error @ np.linalg.solve(sol.covariance[3:, 3:], error)) < 25.0


def test_the_conventional_method_refuses_a_reflection_it_cannot_see_per_point() -> None:
    """Receivers 5 and 6 lose one fan of transmitter 2: each is located from exactly three
    planes, which it fits whatever their errors, so a 0.05 deg reflection on one of them
    moved its point unchecked and Horn published the pulled pose (0.42 mm / 0.48 deg off
    at a stated 0.04 mm). The body's fit to all the rows shows it; clean cycles pass."""
    vis = [v for v in VIS if not (v[0] >= 4 and v[1:] == (2, 2))]
    bad_row = vis.index((4, 2, 1))
    rng = np.random.default_rng(3)
    published = {"clean": 0, "reflection": 0}
    for label, outlier in (("clean", 0.0), ("reflection", np.radians(0.05))):
        for _ in range(20):
            noise = rng.normal(0.0, SIGMA, len(vis))
            noise[bad_row] += outlier
            planes = exact_planes(
                SETUP.array, POINTS, vis, sigma_theta_rad=SIGMA, theta_noise_rad=noise
            )
            sol = solve_pose(planes, SETUP.receivers_obj_mm, method="conventional")
            if isinstance(sol, PoseSolution):
                published[label] += 1
                err = np.concatenate([
                    Rotation.from_matrix(sol.R_obj2glob @ R_TRUE.T).as_rotvec(),
                    sol.T_obj2glob_mm - T_TRUE,
                ])  # fmt: skip
                assert err @ np.linalg.solve(sol.covariance, err) < 30.0  # chi2_6: p ~ 4e-5
            else:
                assert "inconsistent with the noise model" in sol.reason
    assert published == {"clean": 20, "reflection": 0}
