"""Underdetermined or unusable data gives Insufficient (with a reason), never a pose."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from tests.exact_crossings import exact_planes, full_visibility
from tests.seed_setup import load_seed_setup, seed_pose
from wmps_acq.solvers import METHODS, Insufficient, PoseSolution, locate_point, solve_pose
from wmps_acq.solvers.common import undetermined_pose
from wmps_acq.solvers.three_point import solve_three_point

SETUP = load_seed_setup()
R_TRUE, T_TRUE = seed_pose()
POINTS = SETUP.receivers_obj_mm @ R_TRUE.T + T_TRUE
PRIOR = solve_pose(
    exact_planes(SETUP.array, POINTS, full_visibility(6, [1, 2])), SETUP.receivers_obj_mm
)
assert isinstance(PRIOR, PoseSolution)


def assert_insufficient_for_all(planes_receivers: tuple[object, np.ndarray]) -> list[str]:
    planes, receivers = planes_receivers
    reasons = []
    for method in METHODS:
        for prior in (None, PRIOR):
            sol = solve_pose(planes, receivers, method=method, prior=prior)  # type: ignore[arg-type]
            assert isinstance(sol, Insufficient), (method, prior is not None)
            reasons.append(sol.reason)
    return reasons


def test_five_planes() -> None:
    vis = [(0, 1, 1), (0, 1, 2), (2, 2, 1), (2, 2, 2), (4, 1, 1)]
    reasons = assert_insufficient_for_all(
        (exact_planes(SETUP.array, POINTS, vis), SETUP.receivers_obj_mm)
    )
    assert any("5 plane" in r for r in reasons)


def test_collinear_receivers() -> None:
    line = np.array([[0.0, 0.0, 0.0], [0.0, 200.0, 0.0], [0.0, 541.1, 0.0]])
    points = line @ R_TRUE.T + T_TRUE
    planes = exact_planes(SETUP.array, points, full_visibility(3, [1, 2]))
    reasons = assert_insufficient_for_all((planes, line))
    assert any("collinear" in r for r in reasons)


def test_receivers_all_at_one_point() -> None:
    """Placeholder coordinates (every receiver at the origin, which the configuration only
    warns about): the layout test took them for fine (0 < 0 is false) and the solvers
    raised LinAlgError, a solver fault per cycle instead of an insufficient one."""
    one_point = np.zeros((6, 3))
    planes = exact_planes(SETUP.array, one_point + T_TRUE, full_visibility(6, [1, 2]))
    reasons = assert_insufficient_for_all((planes, one_point))
    assert any("one point" in r for r in reasons)


def test_two_receivers_fix_no_rotation_about_their_line() -> None:
    planes = exact_planes(SETUP.array, POINTS, full_visibility(2, [1, 2]))  # 8 planes, rank 5
    assert_insufficient_for_all((planes, SETUP.receivers_obj_mm))


def test_one_transmitter_seeing_one_receiver() -> None:
    planes = exact_planes(SETUP.array, POINTS, [(3, 2, 1), (3, 2, 2)])
    assert_insufficient_for_all((planes, SETUP.receivers_obj_mm))
    assert isinstance(locate_point(planes), Insufficient)


def test_near_singular_information_is_refused_by_the_rank_test() -> None:
    # Three receivers 1 mm off a line: not collinear by the layout test, but the rotation
    # about the line is determined ~1e6 times worse than the rest.
    near_line = np.array([[0.0, 0.0, 0.0], [1e-3, 270.0, 0.0], [0.0, 541.1, 0.0]])
    points = near_line @ R_TRUE.T + T_TRUE
    planes = exact_planes(SETUP.array, points, full_visibility(3, [1, 2]))
    sol = solve_pose(planes, near_line, method="all_planes")
    assert isinstance(sol, Insufficient)
    assert "underdetermined" in sol.reason or "collinear" in sol.reason


def test_bad_input_is_refused_not_raised() -> None:
    planes = exact_planes(SETUP.array, POINTS, full_visibility(6, [1, 2]))
    bad_index = dataclasses.replace(planes, receiver=planes.receiver + 3)
    assert isinstance(solve_pose(bad_index, SETUP.receivers_obj_mm), Insufficient)
    normals = planes.normals.copy()
    normals[4, 1] = np.nan
    assert isinstance(
        solve_pose(dataclasses.replace(planes, normals=normals), SETUP.receivers_obj_mm),
        Insufficient,
    )
    assert isinstance(solve_pose(planes, SETUP.receivers_obj_mm[:, :2]), Insufficient)
    times = planes.time_s.copy()
    times[5] = np.nan  # a pose stamped NaN failed the payload's validation, not the solve
    assert isinstance(PRIOR, PoseSolution)
    for method in METHODS:
        sol = solve_pose(
            dataclasses.replace(planes, time_s=times), SETUP.receivers_obj_mm, method=method,
            prior=PRIOR,
        )  # fmt: skip
        assert isinstance(sol, Insufficient), method


@pytest.mark.parametrize("method", ["conventional", "six_point", "all_planes", "auto"])
def test_empty_plane_set(method: str) -> None:
    planes = exact_planes(SETUP.array, POINTS, [])
    assert isinstance(solve_pose(planes, SETUP.receivers_obj_mm, method=method), Insufficient)


def test_three_point_counts_a_fan_seen_twice_as_one_plane() -> None:
    """Receiver 5 crossed twice by fan 1 of a faster transmitter: 6 rows but 5 distinct
    planes, so with the 3 distances 8 equations for 9 unknowns. three_point took the rows
    for planes and published poses 2.6 mm / 0.6 deg off at a stated 0.05 mm."""
    vis = [(0, 1, 1), (0, 1, 2), (2, 2, 1), (2, 2, 2), (4, 1, 1), (4, 1, 1)]
    planes = exact_planes(SETUP.array, POINTS, vis)
    assert isinstance(PRIOR, PoseSolution)
    sol = solve_pose(planes, SETUP.receivers_obj_mm, method="three_point", prior=PRIOR)
    assert isinstance(sol, Insufficient)
    assert "distinct planes" in sol.reason


def test_the_absolute_bound_is_on_the_receiver_the_covariance_moves_most() -> None:
    """By hand: receivers at the origin and 300 mm along x and along y (RMS radius 200 mm,
    the bound a third of it: 66.7 mm); a 1-sigma turn about z of 0.3 rad moves the two
    off the axis by 90 mm (refused, though the one on the axis does not move), of 0.2 rad
    by 60 mm (a determined pose)."""
    p = np.array([[0.0, 0.0, 0.0], [300.0, 0.0, 0.0], [0.0, 300.0, 0.0]])

    def verdict(turn_rad: float) -> Insufficient | None:
        covariance = np.diag([0.0, 0.0, turn_rad**2, 0.0, 0.0, 0.0])
        return undetermined_pose("m", covariance, np.eye(3), p)

    refused = verdict(0.3)
    assert isinstance(refused, Insufficient)
    assert "move 90 mm (1-sigma), more than 0.33 of the body's 200 mm" in refused.reason
    assert verdict(0.2) is None


def test_three_point_refuses_points_its_equations_leave_undetermined() -> None:
    """Random poses, three receivers with two planes each, one from each fan of either
    transmitter: some layouts leave a direction of the nine coordinates free (a stated
    1-sigma of 1e5-1e7 mm, measured without the bound). Those are refused, also when the
    conditioning bound is lifted (`common.undetermined_pose`); what is published is
    determined, and its covariance honest."""
    rng = np.random.default_rng(1)
    sigma = np.radians(2.0 / 3600.0)
    refused, published = 0, []
    for _ in range(300):
        R = Rotation.from_rotvec(np.radians(20.0) * rng.normal(size=3) / 1.7).as_matrix() @ R_TRUE
        T = T_TRUE + 300.0 * rng.normal(size=3) / 1.7
        tri = rng.choice(6, 3, replace=False)
        vis = [(int(i), int(rng.integers(1, 3)), fan) for i in tri for fan in (1, 2)]
        planes = exact_planes(
            SETUP.array, SETUP.receivers_obj_mm @ R.T + T, vis, sigma_theta_rad=sigma,
            theta_noise_rad=rng.normal(0.0, sigma, len(vis)),
        )  # fmt: skip
        prior = solve_pose(
            exact_planes(SETUP.array, SETUP.receivers_obj_mm @ R.T + T, full_visibility(6, [1, 2])),
            SETUP.receivers_obj_mm,
        )
        assert isinstance(prior, PoseSolution)
        sol = solve_three_point(planes, SETUP.receivers_obj_mm, prior=prior)
        if isinstance(sol, PoseSolution):
            err = np.concatenate([
                Rotation.from_matrix(sol.R_obj2glob @ R.T).as_rotvec(), sol.T_obj2glob_mm - T
            ])  # fmt: skip
            published.append(float(err @ np.linalg.solve(sol.covariance, err)))
            assert sol.std_position_mm.max() < 100.0
        elif "undetermined" in sol.reason:
            refused += 1
            free = solve_three_point(
                planes, SETUP.receivers_obj_mm, prior=prior, max_condition=np.inf
            )  # without the relative bound, the absolute one (a 1-sigma of 1e5-1e7 mm)
            assert isinstance(free, Insufficient)
            assert "not a determined pose" in free.reason
    assert refused >= 1
    assert len(published) >= 250
    assert 4.5 < np.mean(published) < 7.5  # chi2_6: mean 6
