"""The three-point method's published covariance against simulated truth (NEES).

The method (Eqs. 6-7, then Horn) weighs its rows as the paper does; its covariance is its
own first-order response to the rows under the true noise: each crossing's own 2 arcsec
and the relative error a transmitter's revolution shares (the liu2013 scenario's 2 ppm
period jitter, `revolution_noise`). Over N draws the mean NEES of chi2(6) poses lies in
``chi2(6 N) / N``; the intervals below are its 99.9 % ones, the draws seeded.

Where the geometry is regular the covariance is honest: at the ten locations of
simulator/scenarios/liu2013.toml with the paper's occlusion (receivers 1, 3, 5 seen by
transmitters 1, 2, 1: two planes each, Eq. 7 exactly determined) and 7.5 m from the
transmitters. Where it is near-critical (the same six planes at the tracking tests' start
pose) it is not, at full noise: about half the draws are refused (Eq. 7's conditioning,
its roots near a fold), and the published ones, all on one side of the fold, carry a mean
error ~0.5 sigma and a NEES of ~8 (docs/solvers.md). That excess is the method's
nonlinearity, not its covariance algebra: with the noise 100x smaller every draw is
published at a NEES of 6, which the last test holds.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np
from scipy.spatial.transform import Rotation
from scipy.stats import chi2

from simulator.scenario import Scenario
from simulator.scene import Scene
from simulator.truth import Truth
from tests.exact_crossings import exact_angles, exact_planes
from tests.seed_setup import PATTERNS, load_seed_setup
from tests.simulator_seed_experiment import LOCATIONS, SCENARIO
from tests.tracking_scenes import START_MM, START_OPK_DEG
from wmps_acq.geometry import FloatArray, PlaneSet
from wmps_acq.revolution_noise import RevolutionJitter
from wmps_acq.solvers import PoseSolution, solve_pose

SETUP = load_seed_setup()
SIGMA = np.radians(2.0 / 3600.0)
#: A revolution's shared relative error (1-sigma): the scenario's 2 ppm period jitter, the
#: scan angle dividing by the previous revolution's period (`engine.cycle_planes`).
SHARED_E = np.sqrt(2.0) * 2e-6
#: The paper's occlusion: receivers 1, 3, 5 by transmitters 1, 2, 1, both planes each.
BOARD = PATTERNS["three_by_one"]


def _planes(
    R: FloatArray, T: FloatArray, visibility: Sequence[tuple[int, int, int]],
    rng: np.random.Generator, scale: float,
) -> PlaneSet:
    """Exact crossings of the seed target at (R, T), each scan angle off by its own noise
    and its transmitter's revolution error ``theta * e``, both ``scale`` times the
    scenario's, with the planes stating that noise."""
    points = SETUP.receivers_obj_mm @ R.T + T
    theta = exact_angles(SETUP.array, points, visibility)
    tx = np.array([t for _, t, _ in visibility])
    revolution = np.searchsorted(np.unique(tx), tx).astype(np.int64)
    own = np.full(len(visibility), scale * SIGMA)
    shared = scale * SHARED_E * theta
    e = rng.normal(0.0, scale * SHARED_E, int(revolution.max()) + 1)
    error = theta * e[revolution] + rng.normal(0.0, own)
    planes = exact_planes(SETUP.array, points, visibility, theta_noise_rad=error)
    return dataclasses.replace(
        planes, sigma_theta_rad=np.hypot(own, shared),
        jitter=RevolutionJitter(revolution, shared, own),
    )


def _draws(
    R: FloatArray, T: FloatArray, visibility: Sequence[tuple[int, int, int]], n: int,
    seed: int, scale: float = 1.0,
) -> tuple[FloatArray, FloatArray, int]:
    """Forced three_point solves of ``n`` draws from the pose of noise-free crossings of
    every receiver (its prior, as the tracker's previous pose): the NEES and the errors in
    units of their stated 1-sigma of the published ones, and how many were refused."""
    rng = np.random.default_rng(seed)
    points = SETUP.receivers_obj_mm @ R.T + T
    prior = solve_pose(
        exact_planes(SETUP.array, points, PATTERNS["all_by_both"], sigma_theta_rad=SIGMA),
        SETUP.receivers_obj_mm,
    )
    assert isinstance(prior, PoseSolution)
    nees, z = [], []
    for _ in range(n):
        sol = solve_pose(_planes(R, T, visibility, rng, scale), SETUP.receivers_obj_mm,
                         method="three_point", prior=prior)
        if not isinstance(sol, PoseSolution):
            continue
        assert sol.method == "three_point"
        x = np.concatenate([Rotation.from_matrix(sol.R_obj2glob @ R.T).as_rotvec(),
                            sol.T_obj2glob_mm - T])
        nees.append(float(x @ np.linalg.solve(sol.covariance, x)))
        z.append(x / np.sqrt(sol.covariance.diagonal()))
    return np.array(nees), np.array(z), n - len(nees)


def _assert_honest(nees: FloatArray, z: FloatArray) -> None:
    """Mean NEES within chi2(6 N) / N's 99.9 % interval, and no coordinate's mean error
    beyond 3.3 of its standard errors (a bias the covariance does not state)."""
    n = len(nees)
    low, high = chi2.ppf([5e-4, 1 - 5e-4], 6 * n) / n
    assert low < np.mean(nees) < high, (np.mean(nees), low, high)
    assert np.all(np.abs(z.mean(axis=0)) < 3.3 / np.sqrt(n)), z.mean(axis=0)


def test_its_covariance_is_honest_at_the_papers_locations() -> None:
    """40 draws at each of the ten locations, the paper's occlusion (400 in all): the NEES
    averages 6 and the errors have no mean; almost every draw is published."""
    truth = Truth(Scene(Scenario.load(SCENARIO)))
    nees, z, refused = [], [], 0
    for k in range(LOCATIONS):
        R, T = truth.pose_at("target", 5.0 * k + 1.5)  # inside location k's board phase
        e, zk, r = _draws(np.asarray(R), np.asarray(T), BOARD, 40, seed=100 + k)
        nees.append(e)
        z.append(zk)
        refused += r
    assert refused <= 0.05 * 40 * LOCATIONS
    _assert_honest(np.concatenate(nees), np.concatenate(z))


def test_its_covariance_is_honest_far_from_the_transmitters() -> None:
    """7.5 m from both transmitters (twice the paper's distance): the paper's occlusion
    (two planes per receiver, roots checked) and every plane of both transmitters (the
    three receivers spanning the largest triangle, four planes each), 200 draws each."""
    R = Rotation.from_euler("xyz", START_OPK_DEG, degrees=True).as_matrix()  # facing both
    T = np.array([6950.0, 3080.0, 0.0]) - R @ SETUP.receivers_obj_mm.mean(axis=0)
    for tx_distance in np.linalg.norm(
        T + R @ SETUP.receivers_obj_mm.mean(axis=0) - SETUP.array.T_tx2glob_mm, axis=1
    ):
        assert 7000.0 < tx_distance < 8000.0
    for visibility, seed in ((BOARD, 1), (PATTERNS["all_by_both"], 2)):
        nees, z, refused = _draws(R, T, visibility, 200, seed)
        assert refused <= 10
        _assert_honest(nees, z)


def test_near_critical_geometry_is_linear_at_small_noise() -> None:
    """The six planes at the tracking tests' start pose, near a fold of Eq. 7's roots (at
    full noise ~half the draws refused, the rest at NEES ~8): with 1 % of the noise every
    draw is published and the covariance is honest, so the covariance is the estimator's
    own to first order and the excess at full noise is its nonlinearity."""
    R = Rotation.from_euler("xyz", START_OPK_DEG, degrees=True).as_matrix()
    nees, z, refused = _draws(R, START_MM, BOARD, 200, seed=3, scale=0.01)
    assert refused == 0
    _assert_honest(nees, z)
