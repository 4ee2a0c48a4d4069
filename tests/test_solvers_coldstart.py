"""Cold start (no previous pose) on random poses and random visibility patterns of rank 6.

Noise-free crossings: the estimator must return the true pose, or say that it cannot
decide between roots (the 6-plane minimal case can have several exact solutions, and
with little redundancy another root can fit within the noise model's gate); it must
never return a wrong pose as if it were right.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from tests.exact_crossings import exact_planes
from tests.seed_setup import TARGET_CENTRE_MM, load_seed_setup, pose_errors
from wmps_acq.geometry import FloatArray, PlaneSet
from wmps_acq.solvers import Insufficient, PoseSolution, solve_pose

SETUP = load_seed_setup()
N_CASES = 200
SIGMA_THETA = np.radians(2.0 / 3600.0)


def scaled_condition(planes: PlaneSet, points: FloatArray) -> float:
    """Condition of the sigma-weighted pose Jacobian at the truth, rotation scaled to mm."""
    q = points[planes.receiver]
    c = q.mean(axis=0)
    radius = float(np.sqrt(np.mean(np.sum((q - c) ** 2, axis=1))))
    sigma = planes.sigma_theta_rad * np.abs(np.sum(planes.tangents * (q - planes.pivots), axis=1))
    J = np.hstack([np.cross(q - c, planes.normals) / radius, planes.normals]) / sigma[:, None]
    sv = np.linalg.svd(J, compute_uv=False)
    return float(sv[0] / sv[-1])


def random_case(rng: np.random.Generator) -> tuple[FloatArray, FloatArray, PlaneSet]:
    """A random pose in the paper's 3 m x 3 m x 2 m volume and a random rank-6 pattern."""
    while True:
        R = Rotation.random(random_state=rng).as_matrix()
        centre = TARGET_CENTRE_MM + rng.uniform([-1500, -1500, -1000], [1500, 1500, 1000])
        T = centre - R @ SETUP.receivers_obj_mm.mean(axis=0)
        points = SETUP.receivers_obj_mm @ R.T + T
        keep = rng.uniform(0.2, 1.0)
        vis = [(i, t, p) for i in range(6) for t in (1, 2) for p in (1, 2) if rng.random() < keep]
        if len(vis) < 6 or len({v[0] for v in vis}) < 3:
            continue
        planes = exact_planes(SETUP.array, points, vis, sigma_theta_rad=SIGMA_THETA)
        if scaled_condition(planes, points) < 1e5:
            return R, T, planes


def test_cold_start_never_returns_a_wrong_pose() -> None:
    rng = np.random.default_rng(20131101)
    found = undecided = 0
    for _ in range(N_CASES):
        R, T, planes = random_case(rng)
        sol = solve_pose(planes, SETUP.receivers_obj_mm, method="all_planes")
        if isinstance(sol, Insufficient):
            assert "cannot decide between roots" in sol.reason, (len(planes), sol.reason)
            undecided += 1
            continue
        assert isinstance(sol, PoseSolution)
        dT, dR = pose_errors(sol.R_obj2glob, sol.T_obj2glob_mm, R, T)
        assert dT < 1e-6, (len(planes), dT)
        assert dR < 1e-7, (len(planes), dR)
        found += 1
    assert found + undecided == N_CASES
    assert found > 0.8 * N_CASES  # most random patterns are redundant


def minimal_case(rng: np.random.Generator) -> tuple[FloatArray, FloatArray, PlaneSet]:
    """A random pose and 6 random planes of >= 3 receivers, of rank 6."""
    every = [(i, t, p) for i in range(6) for t in (1, 2) for p in (1, 2)]
    while True:
        R = Rotation.random(random_state=rng).as_matrix()
        centre = TARGET_CENTRE_MM + rng.uniform([-1500, -1500, -1000], [1500, 1500, 1000])
        T = centre - R @ SETUP.receivers_obj_mm.mean(axis=0)
        points = SETUP.receivers_obj_mm @ R.T + T
        vis = [every[k] for k in sorted(rng.choice(len(every), 6, replace=False))]
        if len({v[0] for v in vis}) < 3:
            continue
        planes = exact_planes(SETUP.array, points, vis, sigma_theta_rad=SIGMA_THETA)
        if scaled_condition(planes, points) < 1e5:
            return R, T, planes


def test_a_prior_the_body_jumped_away_from_picks_no_wrong_root() -> None:
    """With 6 planes several exact roots pass the gate. From a prior 3 deg / 30 mm off
    (a jump while hidden, a stale prior) LM ended past the true root at another one
    (here 2 of 400, 23 deg off at a stated 0.2 deg). A fit that moved the body beyond the
    prior's reach now takes the root nearest the prior only if it is clearly the nearest
    (here 316 right, 84 refused); a prior at the root picks it at once."""
    rng = np.random.default_rng(3)
    every = [(i, t, p) for i in range(6) for t in (1, 2) for p in (1, 2)]
    verdicts = {"right": 0, "refused": 0}
    for _ in range(400):
        R, T, planes = minimal_case(rng)
        axis, shift = rng.normal(size=3), rng.normal(size=3)
        R0 = Rotation.from_rotvec(np.radians(3.0) * axis / np.linalg.norm(axis)).as_matrix() @ R
        T0 = T + 30.0 * shift / np.linalg.norm(shift)
        prior = solve_pose(
            exact_planes(SETUP.array, SETUP.receivers_obj_mm @ R0.T + T0, every),
            SETUP.receivers_obj_mm,
        )
        assert isinstance(prior, PoseSolution)
        sol = solve_pose(planes, SETUP.receivers_obj_mm, method="all_planes", prior=prior)
        if isinstance(sol, Insufficient):
            verdicts["refused"] += 1
            continue
        err = np.concatenate([
            Rotation.from_matrix(sol.R_obj2glob @ R.T).as_rotvec(), sol.T_obj2glob_mm - T
        ])  # fmt: skip
        # an exact root, or one that its own covariance covers (6 planes can leave a pose
        # loosely fixed); not one 8 deg off at a stated 0.2 deg
        assert err @ np.linalg.solve(sol.covariance, err) < 50.0, pose_errors(
            sol.R_obj2glob, sol.T_obj2glob_mm, R, T
        )
        verdicts["right"] += 1
        near = solve_pose(planes, SETUP.receivers_obj_mm, method="all_planes", prior=sol)
        assert isinstance(near, PoseSolution)  # a prior at the root is within reach
    assert verdicts["right"] > 0
    assert verdicts["refused"] > 0
