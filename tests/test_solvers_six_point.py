"""The six-point method's guards against a wrong minimum (the checks the paper leaves out).

Eq. 10 is satisfied by a reflection as well as by a rotation. With the seed
target's receivers 1, 2, 4 and 6, which lie in (or within 0.08 mm of) its
z_o = 0 plane, the linear start of Eq. 9 often lies nearer the reflection: the
method must still find the rotation, and a fit whose planes disagree beyond
their noise must be refused, not published with the method's own small sigma.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from tests.exact_crossings import exact_planes, noisy_planes
from tests.seed_setup import load_seed_setup, pose_errors, seed_pose
from wmps_acq.solvers import Insufficient, PoseSolution, solve_pose

SETUP = load_seed_setup()
R_TRUE, T_TRUE = seed_pose()
POINTS = SETUP.receivers_obj_mm @ R_TRUE.T + T_TRUE
SIGMA_THETA = np.radians(2.0 / 3600.0)
#: receivers 1, 2, 4, 6 (rows 0, 1, 3, 5): z_o = 0, 0, 0, 0.08 mm
FLAT = (0, 1, 3, 5)


def _both_planes_of_both(receivers: tuple[int, ...]) -> list[tuple[int, int, int]]:
    return [(r, tx, plane) for r in receivers for tx in (1, 2) for plane in (1, 2)]


def test_nearly_coplanar_receivers_give_the_rotation_not_its_reflection() -> None:
    assert np.all(np.abs(SETUP.receivers_obj_mm[list(FLAT), 2]) < 0.1)
    rng = np.random.default_rng(11)
    normalised = []
    for _ in range(100):
        planes = noisy_planes(SETUP.array, POINTS, _both_planes_of_both(FLAT), SIGMA_THETA, rng)
        sol = solve_pose(planes, SETUP.receivers_obj_mm, method="six_point")
        assert isinstance(sol, PoseSolution), sol
        assert np.linalg.det(sol.R_obj2glob) > 0
        dT, dR = pose_errors(sol.R_obj2glob, sol.T_obj2glob_mm, R_TRUE, T_TRUE)
        # within its own stated uncertainty (a reflection was 85-180 degrees off, its
        # stated sigma 0.02 degrees), and fitting its planes as the noise does
        assert dT < 5.0 * float(np.linalg.norm(sol.std_position_mm))
        assert dR < 5.0 * float(np.linalg.norm(sol.std_rotation_deg))
        assert sol.rms_residual_mm < 0.05
        normalised.append(dR / float(np.linalg.norm(sol.std_rotation_deg)))
    assert np.percentile(normalised, 95) < 3.0


def test_receivers_in_one_coordinate_plane_are_refused_for_the_right_reason() -> None:
    planes = exact_planes(SETUP.array, POINTS, _both_planes_of_both((0, 1, 3)))
    assert len(planes) == 12
    sol = solve_pose(planes, SETUP.receivers_obj_mm, method="six_point")
    assert isinstance(sol, Insufficient)
    assert "column of zeros" in sol.reason
    fewer = solve_pose(planes.select(np.arange(11)), SETUP.receivers_obj_mm, method="six_point")
    assert isinstance(fewer, Insufficient)
    assert "needs >= 12" in fewer.reason


def test_a_plane_far_off_its_noise_is_refused_not_published() -> None:
    planes = exact_planes(SETUP.array, POINTS, _both_planes_of_both(tuple(range(6))))
    good = solve_pose(planes, SETUP.receivers_obj_mm, method="six_point")
    assert isinstance(good, PoseSolution)
    offsets = planes.offsets.copy()
    offsets[5] += 2.0  # one crossing 2 mm off: ~1,000 sigma at the seed setup's range
    bad = solve_pose(
        dataclasses.replace(planes, offsets=offsets), SETUP.receivers_obj_mm, method="six_point"
    )
    assert isinstance(bad, Insufficient)
    assert "inconsistent with the noise model" in bad.reason
