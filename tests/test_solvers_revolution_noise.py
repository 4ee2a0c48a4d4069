"""Crossings that share a revolution's error: whitening, the fit, honest covariances.

The independent truths: the dense covariance of the rows (own noise on the
diagonal, ``lever * shared`` fully correlated within a revolution) and its
inverse or Cholesky factor, against the rank-one whitening of the hot path;
and Monte Carlo draws of the error model itself on the seed paper's setup.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from simulator.emulator import Emulator
from tests.exact_crossings import exact_angles, exact_planes
from tests.seed_setup import PATTERNS, fit_near_truth, load_seed_setup, seed_pose
from tests.service_harness import offline_poses
from tests.tracking_scenes import moves
from tests.tracking_scenes import scenario as tracking_scenario
from wmps_acq.demo.run import demo_config
from wmps_acq.geometry import FloatArray, PlaneSet
from wmps_acq.revolution_noise import RevolutionJitter
from wmps_acq.solvers import PointSolution, PoseSolution, solve_pose
from wmps_acq.solvers.lm import Rows, refine
from wmps_acq.solvers.locate import locate_point, offset_sensitivity
from wmps_acq.solvers.model import lever, rms_radius, sigma_mm
from wmps_acq.solvers.reference import dense_covariance

SETUP = load_seed_setup()
R_TRUE, T_TRUE = seed_pose()
POINTS = SETUP.receivers_obj_mm @ R_TRUE.T + T_TRUE
SIGMA = np.radians(2.0 / 3600.0)
#: Relative revolution error of the Monte Carlo (1-sigma): at theta ~ 3 rad the shared part
#: is ~3 times a crossing's own 2 arcsec, the regime where treating it as independent fails.
SHARED_E = 1e-5


@pytest.mark.parametrize("robust_weights", [False, True])
def test_whitening_gives_the_generalised_least_squares_quantities(robust_weights: bool) -> None:
    """|W S r|^2, (W S J)^T (W S J) and (W S J)^T W S r are r^T C^-1 r, J^T C^-1 J and
    J^T C^-1 r of the dense covariance, for levers of both signs, with the a-priori sigmas
    and with sigmas raised by robust weights; and so for any subset of the rows."""
    rng = np.random.default_rng(11)
    n = 30
    jitter = RevolutionJitter(
        rng.integers(0, 5, n).astype(np.int64), rng.uniform(2e-6, 3e-5, n), np.full(n, SIGMA)
    )
    _, dense = np.unique(jitter.revolution, return_inverse=True)
    jitter = dataclasses.replace(jitter, revolution=dense.astype(np.int64))
    lever = rng.uniform(500.0, 5000.0, n) * rng.choice([-1.0, 1.0], n)
    marginal = np.hypot(jitter.shared_rad, jitter.plain_rad) * np.abs(lever)
    sigma = marginal / np.sqrt(rng.uniform(0.2, 1.0, n)) if robust_weights else marginal
    r, J = rng.normal(0.0, 0.01, n), rng.normal(0.0, 1.0, (n, 6))
    for rows in (np.arange(n), np.flatnonzero(rng.random(n) < 0.6)):
        sub = jitter.select(rows)
        assert set(sub.revolution.tolist()) == set(range(int(sub.revolution.max()) + 1))
        lev, sig = lever[rows], sigma[rows]
        noise = sub.inflated(sig, lev) if robust_weights else sub.at(lev)
        z, Jw = noise.residuals(r[rows]), noise.jacobian(J[rows])
        C_inv = np.linalg.inv(dense_covariance(sub, lev, sig))
        np.testing.assert_allclose(z @ z, r[rows] @ C_inv @ r[rows], rtol=1e-9)
        np.testing.assert_allclose(Jw.T @ Jw, J[rows].T @ C_inv @ J[rows], rtol=1e-9, atol=1e-6)
        np.testing.assert_allclose(Jw.T @ z, J[rows].T @ C_inv @ r[rows], rtol=1e-9, atol=1e-9)


def test_whitening_of_several_poses_at_once_is_each_pose_alone() -> None:
    rng = np.random.default_rng(12)
    n = 20
    jitter = RevolutionJitter(np.repeat(np.arange(4), 5), rng.uniform(1e-6, 1e-5, n),
                              np.full(n, SIGMA))
    levers = -rng.uniform(500.0, 5000.0, (3, n))
    r, J = rng.normal(size=(3, n)), rng.normal(size=(3, n, 6))
    both = jitter.at(levers)
    for k in range(3):
        one = jitter.at(levers[k])
        np.testing.assert_allclose(both.residuals(r)[k], one.residuals(r[k]), rtol=1e-13)
        np.testing.assert_allclose(both.jacobian(J)[k], one.jacobian(J[k]), rtol=1e-13)


def _correlated_planes(rng: np.random.Generator, shared_e: float) -> PlaneSet:
    """The seed setup seen by both transmitters, each revolution's angles off by
    ``theta * e`` (one e per transmitter) plus each crossing's own noise."""
    vis = PATTERNS["all_by_both"]
    theta = exact_angles(SETUP.array, POINTS, vis)
    tx = np.array([t for _, t, _ in vis])
    revolution = np.searchsorted(np.unique(tx), tx).astype(np.int64)
    e = rng.normal(0.0, shared_e, int(revolution.max()) + 1)
    error = theta * e[revolution] + rng.normal(0.0, SIGMA, len(vis))
    planes = exact_planes(SETUP.array, POINTS, vis, sigma_theta_rad=SIGMA, theta_noise_rad=error)
    shared = shared_e * theta
    return dataclasses.replace(
        planes,
        sigma_theta_rad=np.hypot(SIGMA, shared),
        jitter=RevolutionJitter(revolution, shared, np.full(len(vis), SIGMA)),
    )


def test_hot_path_is_the_generalised_least_squares_fit() -> None:
    """`lm.refine` on rows sharing a revolution's noise solves the problem scipy's
    least_squares solves with the rows whitened by the dense covariance's Cholesky factor."""
    rng = np.random.default_rng(21)
    for _ in range(3):
        planes = _correlated_planes(rng, SHARED_E)
        R, T, R_ref, T_ref = fit_near_truth(planes, rng)
        assert np.linalg.norm(T - T_ref) < 1e-6
        assert Rotation.from_matrix(R @ R_ref.T).magnitude() < 1e-9
        # and it is a different problem from the independent one (the test can fail)
        _, _, _, T_independent = fit_near_truth(dataclasses.replace(planes, jitter=None), rng)
        assert np.linalg.norm(T_independent - T_ref) > 1e-3


def _nees(solution: PoseSolution) -> float:
    w = Rotation.from_matrix(solution.R_obj2glob @ R_TRUE.T).as_rotvec()
    x = np.concatenate([w, solution.T_obj2glob_mm - T_TRUE])
    return float(x @ np.linalg.solve(solution.covariance, x))


def test_static_covariance_is_honest_when_revolutions_share_their_error() -> None:
    """Monte Carlo of the error model: with the shared part modelled, the poses' NEES
    averages its 6 degrees of freedom and the position errors are smaller than when the
    same crossings are weighed as independent (which under-states the covariance)."""
    rng = np.random.default_rng(22)
    whitened: list[float] = []
    independent: list[float] = []
    err_w: list[float] = []
    err_i: list[float] = []
    for _ in range(300):
        planes = _correlated_planes(rng, SHARED_E)
        for sink, errs, p in ((whitened, err_w, planes),
                              (independent, err_i, dataclasses.replace(planes, jitter=None))):
            sol = solve_pose(p, SETUP.receivers_obj_mm)
            assert isinstance(sol, PoseSolution)
            sink.append(_nees(sol))
            errs.append(float(np.linalg.norm(sol.T_obj2glob_mm - T_TRUE)))
    # 300 draws of chi2(6): the mean is 6 +- 0.2 (1 sigma)
    assert 5.3 < np.mean(whitened) < 6.7
    assert np.mean(independent) > 1.3 * np.mean(whitened)
    assert np.sqrt(np.mean(np.square(err_w))) < np.sqrt(np.mean(np.square(err_i)))


@pytest.mark.parametrize("method", ["conventional", "three_point", "six_point"])
def test_the_paper_methods_covariance_is_their_own_under_shared_revolution_noise(
    method: str,
) -> None:
    """The seed paper's methods weigh the crossings as independent (as the paper does), but
    the covariance they report is their estimator's under the true noise, a revolution's
    error shared by its crossings: over 300 draws of the error model the NEES averages 6
    (it was 8.8, 8.6 and 15.0 with the shared part counted as independent)."""
    rng = np.random.default_rng(23)
    prior = solve_pose(_correlated_planes(rng, 0.0), SETUP.receivers_obj_mm)  # three_point's
    assert isinstance(prior, PoseSolution)
    nees = []
    for _ in range(300):
        sol = solve_pose(_correlated_planes(rng, SHARED_E), SETUP.receivers_obj_mm,
                         method=method, prior=prior)
        assert isinstance(sol, PoseSolution)
        assert sol.method == method
        nees.append(_nees(sol))
    assert 5.3 < np.mean(nees) < 6.7  # 300 draws of chi2(6): 6 +- 0.2 (1 sigma)


@pytest.mark.parametrize("configured", ["scenario", "auto"])
def test_a_still_body_under_jittering_transmitters_stays_still_with_honest_poses(
    configured: str,
) -> None:
    """The seed setup's still target, its transmitters' periods jittering by 10 ppm,
    through the service's decoding, assembler and tracker: the scatter of the static
    poses is what their covariance says (NEES ~ 6), so the stillness test keeps calling
    the body still and its poses come from the static solver, not from a track that
    believes the body moves; with the jitter configured (the scenario's) or measured by
    the assembler (``"auto"``, from 30 revolutions on: the poses after 4 s)."""
    sc = tracking_scenario(moves(0.0), 8.0, rate_jitter=1e-5)
    emulator = Emulator(sc)
    config = demo_config(sc, ("127.0.0.1", 1883), 5005)
    if configured == "auto":
        solver = config.solver.model_copy(update={"period_jitter_ppm": "auto"})
        config = config.model_copy(update={"solver": solver})
    poses, _ = offline_poses(config, list(emulator.datagrams(sc.duration_s)))
    clock = emulator.truth.clock(sc.processors[0].id)
    late = [p for p in poses if clock.true_time(p.t) > 4.0]
    assert len(late) > 100
    nees = []
    for pose in late:
        R_true, T_true = emulator.truth.pose_at("target", clock.true_time(pose.t))
        w = Rotation.from_matrix(np.array(pose.rotation) @ R_true.T).as_rotvec()
        x = np.concatenate([w, np.array(pose.position_mm) - T_true])
        assert pose.covariance is not None
        nees.append(float(x @ np.linalg.solve(np.array(pose.covariance), x)))
    moving = sum(p.source == "track" for p in late)
    assert moving <= 0.02 * len(late)
    assert 4.5 < np.mean(nees) < 7.5


def test_the_fit_stops_at_the_rounding_floor_of_chi2() -> None:
    """Near the minimum a GN step of ~1e-8 mm can raise chi2 by its own rounding (residuals
    are differences of ~4 m terms); such a step ends the fit as converged instead of being
    retried with ever more damping (which took up to 16 iterations here, 3 now)."""
    rng = np.random.default_rng(5)
    radius = rms_radius(SETUP.receivers_obj_mm)
    for _ in range(100):
        planes = _correlated_planes(rng, SHARED_E)
        rows = Rows(planes, SETUP.receivers_obj_mm[planes.receiver])
        fit = refine(rows, R_TRUE[None], T_TRUE[None], radius_mm=radius)
        assert fit.converged[0]
        assert fit.iterations <= 4


def test_a_located_point_is_the_generalised_least_squares_intersection() -> None:
    """`locate_point` on planes whose revolution noise is shared: the GLS intersection with
    the dense covariance at the point (``(A^T C^-1 A)^-1 A^T C^-1 b``) and its covariance;
    over 400 draws its NEES averages the 3 degrees of freedom."""
    rng = np.random.default_rng(31)
    nees = []
    for k in range(400):
        planes = _correlated_planes(rng, SHARED_E)
        planes = planes.select(planes.receiver == 0)  # both transmitters' fans: 4 planes
        assert planes.jitter is not None
        # (the maths of the intersection: under this shared noise two of the four crossings
        # have redundancy ~0.04, a point the service would refuse: test_solvers_redundancy)
        sol = locate_point(planes, min_redundancy=0.0)
        assert isinstance(sol, PointSolution)
        x = sol.position_mm
        if k < 5:
            q = np.repeat(x[None, :], len(planes), axis=0)
            C = dense_covariance(planes.jitter, lever(planes, q), sigma_mm(planes, q))
            A, b = planes.normals, -planes.offsets
            info = A.T @ np.linalg.solve(C, A)
            np.testing.assert_allclose(x, np.linalg.solve(info, A.T @ np.linalg.solve(C, b)),
                                       rtol=0, atol=1e-9)
            np.testing.assert_allclose(sol.covariance_mm2, np.linalg.inv(info), rtol=1e-9)
        d = x - POINTS[0]
        nees.append(float(d @ np.linalg.solve(sol.covariance_mm2, d)))
    assert 2.75 < np.mean(nees) < 3.3  # 400 draws of chi2(3): 3 +- 0.12


def test_a_located_points_sensitivity_is_its_response_to_a_scan_angle_error() -> None:
    """`offset_sensitivity` times the levers is d position / d theta of each plane used
    (against the point located again from planes with one scan angle moved by 1e-7 rad,
    weighed alike), and with the shared revolution noise it gives back the point's
    covariance."""
    vis = PATTERNS["all_by_both"]
    own = np.flatnonzero([r == 0 for r, _, _ in vis])
    noise = _correlated_planes(np.random.default_rng(32), SHARED_E)  # its weighing

    def planes_of(moved: FloatArray) -> PlaneSet:
        planes = exact_planes(SETUP.array, POINTS, vis, theta_noise_rad=moved)
        return dataclasses.replace(
            planes, sigma_theta_rad=noise.sigma_theta_rad, jitter=noise.jitter
        ).select(own)

    def located(moved: FloatArray) -> PointSolution:
        sol = locate_point(planes_of(moved), min_redundancy=0.0)  # (as above)
        assert isinstance(sol, PointSolution)
        return sol

    sol = located(np.zeros(len(vis)))
    np.testing.assert_array_equal(sol.plane_rows, np.arange(len(own)))
    exact = planes_of(np.zeros(len(vis)))
    at_point = np.broadcast_to(sol.position_mm, exact.normals.shape)
    sensitivity = offset_sensitivity(exact, sol) * lever(exact, at_point)
    assert noise.jitter is not None
    jitter = noise.jitter.select(own)
    shared = (sensitivity * jitter.shared_rad) @ jitter.membership
    np.testing.assert_allclose(
        (sensitivity * jitter.plain_rad**2) @ sensitivity.T + shared @ shared.T,
        sol.covariance_mm2, rtol=1e-6,
    )
    step = 1e-7
    for k, row in enumerate(own):
        moved = np.zeros(len(vis))
        moved[row] = step
        np.testing.assert_allclose((located(moved).position_mm - sol.position_mm) / step,
                                   sensitivity[:, k], rtol=1e-4, atol=1e-3)
