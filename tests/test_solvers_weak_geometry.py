"""Weakly determined minimal geometry: a covariance evaluated at the estimate must not
understate the uncertainty where the information changes fast across its 1-sigma region.

Receivers 1, 3, 5 each seen by one transmitter (6 planes, seed_setup's "three_by_one") at
the tracking tests' start pose, 3.4-3.6 m from both transmitters, is a near-critical
geometry: at the truth the 1-sigma about z is ~2.8 deg, and the estimates land where the
information is larger (its covariance 3-7x smaller than the one at the truth). Before the
linearity check such poses were published with that covariance (NEES mean 10.3, 8.4 % of
them beyond chi2_6's 99.9 % quantile). The truth here is the simulated pose, and the
covariance at the truth is computed from the same crossings, independently of the solver.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from tests.exact_crossings import exact_planes, noisy_planes
from tests.seed_setup import PATTERNS, load_seed_setup, seed_pose
from tests.tracking_scenes import START_MM, START_OPK_DEG
from wmps_acq.geometry import FloatArray, PlaneSet
from wmps_acq.solvers import Insufficient, PoseSolution, solve_pose
from wmps_acq.solvers.lm import Rows
from wmps_acq.solvers.model import information, rms_radius

SIGMA = np.radians(2.0 / 3600.0)


def _covariance_at(
    planes: PlaneSet, receivers: FloatArray, R: FloatArray, T: FloatArray
) -> FloatArray:
    """The first-order covariance (contract order) of these crossings at the pose (R, T)."""
    used = np.unique(planes.receiver)
    rows = Rows(planes, receivers[planes.receiver])
    Jw, c, _, _ = rows.weighted_jacobian(R, T)
    cov: FloatArray = information(Jw, c - T, max(rms_radius(receivers[used]), 1.0)).covariance
    return cov


def test_near_critical_six_planes_are_not_published_with_an_understated_covariance() -> None:
    setup = load_seed_setup()
    rng = np.random.default_rng(7)
    R = Rotation.from_euler("xyz", START_OPK_DEG, degrees=True).as_matrix()
    T = START_MM
    P = setup.receivers_obj_mm @ R.T + T
    prior = solve_pose(
        exact_planes(setup.array, P, PATTERNS["all_by_both"], sigma_theta_rad=SIGMA),
        setup.receivers_obj_mm,
    )
    assert isinstance(prior, PoseSolution)
    refused_as_nonlinear = 0
    for _ in range(40):
        planes = noisy_planes(setup.array, P, PATTERNS["three_by_one"], SIGMA, rng)
        sol = solve_pose(planes, setup.receivers_obj_mm, prior=prior)
        if isinstance(sol, Insufficient):
            refused_as_nonlinear += "not determined to first order" in sol.reason
            continue
        # published: its covariance must cover the one at the truth (within 2x in variance)
        at_truth = _covariance_at(planes, setup.receivers_obj_mm, R, T)
        understated = float(np.linalg.eigvals(np.linalg.solve(sol.covariance, at_truth)).real.max())
        assert understated <= 2.0, f"covariance {understated:.3g}x smaller than at the truth"
    assert refused_as_nonlinear > 0


def test_well_determined_weak_patterns_keep_their_covariance() -> None:
    """At the seed pose the same minimal patterns are nearly linear (factor 1.001-1.009):
    published, with the covariance at the estimate unchanged and consistent with the truth."""
    setup = load_seed_setup()
    rng = np.random.default_rng(3)
    R, T = seed_pose()
    P = setup.receivers_obj_mm @ R.T + T
    prior = solve_pose(
        exact_planes(setup.array, P, PATTERNS["all_by_both"], sigma_theta_rad=SIGMA),
        setup.receivers_obj_mm,
    )
    assert isinstance(prior, PoseSolution)
    for name in ("three_by_one", "four_by_one", "all_by_tx1"):
        nees = []
        for _ in range(10):
            planes = noisy_planes(setup.array, P, PATTERNS[name], SIGMA, rng)
            sol = solve_pose(planes, setup.receivers_obj_mm, prior=prior, robust=False)
            assert isinstance(sol, PoseSolution), (name, sol)
            at_sol = _covariance_at(
                planes, setup.receivers_obj_mm, sol.R_obj2glob, sol.T_obj2glob_mm
            )
            np.testing.assert_allclose(sol.covariance, at_sol, rtol=1e-9, atol=1e-18)
            e = np.concatenate(
                [Rotation.from_matrix(sol.R_obj2glob @ R.T).as_rotvec(), sol.T_obj2glob_mm - T]
            )
            nees.append(float(e @ np.linalg.solve(sol.covariance, e)))
        assert max(nees) < 22.46, (name, nees)
