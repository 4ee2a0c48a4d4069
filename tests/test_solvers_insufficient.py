"""Underdetermined or unusable data gives Insufficient (with a reason), never a pose."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from tests.exact_crossings import exact_planes, full_visibility
from tests.seed_setup import load_seed_setup, seed_pose
from wmps_acq.solvers import METHODS, Insufficient, PoseSolution, locate_point, solve_pose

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
