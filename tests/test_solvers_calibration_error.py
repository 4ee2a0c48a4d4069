"""The calibration's uncertainty carried into poses and points, against Monte Carlo truth.

The truth is the solvers themselves: the seed setup's exact scan angles (no angle
noise) solved with transmitters whose extrinsics are drawn from their stated
1-sigma, as a calibration that good would be wrong. The poses' and points' spread
over the draws must be what `calibration_error` predicts from the stated 1-sigma
alone.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from tests.exact_crossings import exact_angles
from tests.seed_setup import PATTERNS, load_seed_setup, seed_pose
from wmps_acq.geometry import FloatArray, PlaneSet, TransmitterArray
from wmps_acq.revolution_noise import RevolutionJitter
from wmps_acq.solvers import PointSolution, PoseSolution, locate_point, solve_pose
from wmps_acq.solvers.calibration_error import (
    _derivatives,
    point_calibration_covariance,
    pose_calibration_covariance,
)

#: Stated 1-sigma of each transmitter's extrinsics: rotation about global x, y, z (rad),
#: then translation (mm); different per axis, so that a swapped axis shows, and the
#: rotation's share the larger, so that a rotation about another centre than the
#: transmitter's origin (transmitter 1 stands 3 m from the global one) shows too.
STD = np.array([*np.radians(np.array([2.0, 4.0, 1.0]) / 3600), 0.005, 0.01, 0.008])
#: The same 1-sigmas, strongly correlated (as a bundle adjustment's rotation and
#: translation errors are): correlations of B B^T + 0.05 I, B a fixed random 6 x 2.
_B = np.random.default_rng(3).normal(size=(6, 2))
_CORRELATION = _B @ _B.T + 0.05 * np.eye(6)
_CORRELATION /= np.sqrt(np.outer(np.diag(_CORRELATION), np.diag(_CORRELATION)))
COVARIANCES = {
    "independent": np.diag(STD**2),
    "correlated": _CORRELATION * np.outer(STD, STD),
}
#: Stated 1-sigma of each transmitter's intrinsics (`INTRINSIC_NAMES`: n1 tilt, n2 tilt,
#: n2 azimuth in rad, delta_d in mm), as a maker's certificate might; n2's tilt and
#: delta_d correlated (-0.6), as a fit of both to the same data makes them.
INTRINSIC_STD = np.array([*np.radians(np.array([2.0, 3.0, 4.0]) / 3600), 0.01])
_INTRINSIC_CORRELATION = np.eye(4)
_INTRINSIC_CORRELATION[1, 3] = _INTRINSIC_CORRELATION[3, 1] = -0.6
INTRINSIC_COVARIANCE = _INTRINSIC_CORRELATION * np.outer(INTRINSIC_STD, INTRINSIC_STD)
DRAWS = 300
#: The mean of DRAWS squared Mahalanobis distances with P degrees of freedom has 1-sigma
#: sqrt(2 P / DRAWS) (0.2 for a pose, 0.14 for a point): 4 sigma either side.
NEES_SIGMAS = 4.0
#: Planes weighed with an angle sigma far above the calibration's effect, so that every
#: biased fit passes its consistency gate (the weights' scale does not change S).
WEIGHT_SIGMA_RAD = 1e-4

SETUP = load_seed_setup()
R_TRUE, T_TRUE = seed_pose()
POINTS = SETUP.receivers_obj_mm @ R_TRUE.T + T_TRUE


def stated(
    array: TransmitterArray,
    covariance: FloatArray | None = COVARIANCES["independent"],
    rng: np.random.Generator | None = None,
    intrinsic: FloatArray | None = None,
) -> TransmitterArray:
    """The transmitters with ``covariance`` (extrinsics) and ``intrinsic`` (intrinsics)
    stated, each part moved by an error drawn from its covariance (with ``rng``): an
    intrinsic angle turns its initial normal along `intrinsic_directions`."""
    out = []
    for k, t in enumerate(array.transmitters):
        R, T, n1, n2, delta_d = t.R_tx2glob, t.T_tx2glob_mm, t.n1, t.n2, t.delta_d_mm
        if rng is not None and covariance is not None:
            error = rng.multivariate_normal(np.zeros(6), covariance)
            R = Rotation.from_rotvec(error[:3]).as_matrix() @ R
            T = T + error[3:]
        if rng is not None and intrinsic is not None:
            a = rng.multivariate_normal(np.zeros(4), intrinsic)
            b = array.intrinsic_directions_tx[k]
            n1, n2, delta_d = n1 + a[0] * b[0], n2 + a[1] * b[1] + a[2] * b[2], delta_d + a[3]
        out.append(dataclasses.replace(
            t, R_tx2glob=R, T_tx2glob_mm=T, n1=n1, n2=n2, delta_d_mm=delta_d,
            extrinsic_covariance=covariance, intrinsic_covariance=intrinsic,
        ))  # fmt: skip
    return TransmitterArray(out)


def planes_through(
    array: TransmitterArray, visibility: list[tuple[int, int, int]], *, shared: bool = False
) -> PlaneSet:
    """The true crossings' angles turned into planes by ``array``'s calibration; with
    ``shared``, weighed as sharing one revolution's error per transmitter (its part of a
    crossing's sigma grows with the scan angle, as period jitter's does), so that the
    fit and the propagation both whiten the rows."""
    theta = exact_angles(SETUP.array, POINTS, visibility)
    tx_ids = np.array([tx for _, tx, _ in visibility])
    tx_rows = np.array([array.index_of(tx) for tx in tx_ids])
    normals, offsets, tangents, pivots = array.planes(
        tx_rows, np.array([p - 1 for _, _, p in visibility]), theta
    )
    n = len(visibility)
    sigma, jitter = np.full(n, WEIGHT_SIGMA_RAD), None
    if shared:
        jitter = RevolutionJitter(tx_rows, WEIGHT_SIGMA_RAD * theta / np.pi, sigma)
        sigma = np.hypot(jitter.shared_rad, jitter.plain_rad)
    return PlaneSet(
        normals, offsets, tangents, pivots,
        receiver=np.array([r for r, _, _ in visibility]),
        transmitter=tx_ids,
        plane=np.array([p for _, _, p in visibility]),
        time_s=np.zeros(n),
        sigma_theta_rad=sigma,
        jitter=jitter,
    )  # fmt: skip


def mean_nees(errors: list[FloatArray], covariances: list[FloatArray]) -> float:
    pairs = zip(errors, covariances, strict=True)
    return float(np.mean([e @ np.linalg.solve(C, e) for e, C in pairs]))


def prior_at_truth() -> PoseSolution:
    """A pose at the truth, the three-point method's start."""
    prior = solve_pose(
        planes_through(SETUP.array, PATTERNS["all_by_both"]), SETUP.receivers_obj_mm,
        method="all_planes",
    )  # fmt: skip
    assert isinstance(prior, PoseSolution)
    return prior


@pytest.mark.parametrize(
    ("method", "pattern", "stated_as", "shared"),
    [
        ("all_planes", "all_by_both", "independent", False),
        ("all_planes", "paper_occlusion", "independent", False),
        ("all_planes", "single_fans_crossed", "independent", False),
        ("all_planes", "all_by_both", "correlated", False),
        ("all_planes", "paper_occlusion", "correlated", False),
        ("all_planes", "all_by_both", "correlated", True),
        # the paper's methods, each with its own response to its rows
        ("conventional", "all_by_both", "correlated", True),
        ("six_point", "all_by_both", "independent", False),
        ("six_point", "paper_occlusion", "correlated", False),
        ("three_point", "paper_occlusion", "correlated", False),
        # the intrinsics' uncertainty, alone and with the extrinsics'
        ("all_planes", "all_by_both", "intrinsics", False),
        ("all_planes", "single_fans_crossed", "intrinsics", False),
        ("all_planes", "paper_occlusion", "both", True),
        ("conventional", "all_by_both", "both", False),
        ("six_point", "all_by_both", "intrinsics", False),
    ],
)
def test_pose_spread_under_drawn_calibrations_is_the_predicted_one(
    method: str, pattern: str, stated_as: str, shared: bool
) -> None:
    rng = np.random.default_rng(7)
    prior = prior_at_truth()
    extrinsic = COVARIANCES.get("correlated" if stated_as == "both" else stated_as)
    intrinsic = INTRINSIC_COVARIANCE if stated_as in ("intrinsics", "both") else None
    errors, covariances = [], []
    for _ in range(DRAWS):
        array = stated(SETUP.array, extrinsic, rng, intrinsic)
        planes = planes_through(array, PATTERNS[pattern], shared=shared)
        pose = solve_pose(planes, SETUP.receivers_obj_mm, method=method, prior=prior)
        assert isinstance(pose, PoseSolution), pose
        assert pose.method == method
        w = Rotation.from_matrix(pose.R_obj2glob @ R_TRUE.T).as_rotvec()  # left, as covariance
        errors.append(np.concatenate([w, pose.T_obj2glob_mm - T_TRUE]))
        C = pose_calibration_covariance(planes, SETUP.receivers_obj_mm, pose, array)
        assert C is not None
        covariances.append(C)
    assert abs(mean_nees(errors, covariances) - 6.0) < NEES_SIGMAS * np.sqrt(12 / DRAWS)
    spread = np.std(errors, axis=0)
    predicted = np.sqrt(np.diag(np.mean(covariances, axis=0)))
    # each 1-sigma within 4 of its own sampling sigmas (1 / sqrt(2 DRAWS), 4 %)
    np.testing.assert_allclose(spread, predicted, rtol=0.17)


@pytest.mark.parametrize(
    ("method", "pattern"),
    [("conventional", "all_by_both"), ("six_point", "all_by_both"),
     ("six_point", "paper_occlusion"), ("three_point", "paper_occlusion")],
)  # fmt: skip
def test_a_paper_methods_row_sensitivity_is_its_response_to_a_rows_offset(
    method: str, pattern: str
) -> None:
    """Against the pose solved again with one row's offset moved by 1e-4 mm (weighed
    with the shared revolution noise, which the conventional method's location uses)."""
    planes = planes_through(SETUP.array, PATTERNS[pattern], shared=True)
    prior = prior_at_truth()
    pose = solve_pose(planes, SETUP.receivers_obj_mm, method=method, prior=prior)
    assert isinstance(pose, PoseSolution)
    H = pose.row_sensitivity
    assert H is not None
    assert H.shape == (6, pose.n_planes)
    step = 1e-4
    largest = np.abs(H).max(axis=1)  # each component's scale (rad or mm per mm)
    for column, row in enumerate(pose.plane_rows):
        moved = dataclasses.replace(planes, offsets=planes.offsets.copy())
        moved.offsets[row] += step
        again = solve_pose(moved, SETUP.receivers_obj_mm, method=method, prior=prior)
        assert isinstance(again, PoseSolution)
        w = Rotation.from_matrix(again.R_obj2glob @ pose.R_obj2glob.T).as_rotvec()
        response = np.concatenate([w, again.T_obj2glob_mm - pose.T_obj2glob_mm]) / step
        # within 1e-5 of each component's largest response (measured: 4e-7 to 1.1e-6)
        off = np.abs(response - H[:, column]) / largest
        assert off.max() < 1e-5, (row, off)


def test_a_rows_derivatives_are_its_residuals_response_to_each_parameter() -> None:
    """Against the planes built again with one calibration parameter of one transmitter
    moved by a small step (its extrinsics as the covariance's ``R <- exp([w]x) R``,
    ``T <- T + dT``; an intrinsic angle turning its initial normal along its direction,
    delta_d added), each row's residual at its receiver's true point."""
    array = stated(SETUP.array, COVARIANCES["independent"], None, INTRINSIC_COVARIANCE)
    visibility = PATTERNS["all_by_both"]
    planes = planes_through(array, visibility)
    q = POINTS[planes.receiver]
    k, derivatives = _derivatives(planes, q, array)
    assert derivatives.shape == (len(planes), 10)
    theta = exact_angles(SETUP.array, POINTS, visibility)
    tx_rows = np.array([array.index_of(tx) for _, tx, _ in visibility])
    fans = np.array([p - 1 for _, _, p in visibility])
    steps = np.array([1e-7] * 3 + [1e-4] * 3 + [1e-7] * 3 + [1e-4])
    for moved in range(2):
        for parameter, step in enumerate(steps):
            t = array.transmitters[moved]
            R, T, n1, n2, delta_d = t.R_tx2glob, t.T_tx2glob_mm, t.n1, t.n2, t.delta_d_mm
            if parameter < 3:
                R = Rotation.from_rotvec(step * np.eye(3)[parameter]).as_matrix() @ R
            elif parameter < 6:
                T = T + step * np.eye(3)[parameter - 3]
            elif parameter < 9:
                b = array.intrinsic_directions_tx[moved, parameter - 6]
                n1, n2 = (n1 + step * b, n2) if parameter == 6 else (n1, n2 + step * b)
            else:
                delta_d = delta_d + step
            others = list(array.transmitters)
            others[moved] = dataclasses.replace(
                t, R_tx2glob=R, T_tx2glob_mm=T, n1=n1, n2=n2, delta_d_mm=delta_d
            )
            normals, offsets, _, _ = TransmitterArray(others).planes(tx_rows, fans, theta)
            response = (np.einsum("ij,ij->i", normals, q) + offsets
                        - (np.einsum("ij,ij->i", planes.normals, q) + planes.offsets)) / step
            expected = np.where(k == moved, derivatives[:, parameter], 0.0)
            scale = float(np.abs(derivatives[:, parameter]).max())
            np.testing.assert_allclose(response, expected, rtol=0.0, atol=1e-5 * scale)


def test_a_pose_from_one_transmitters_rows_moves_with_that_transmitter() -> None:
    """Hand-derived truth: the three-point method on three receivers that transmitter 1
    alone sees measures the body in that transmitter's frame, so a calibration error
    carries the body rigidly with it: the pose's rotation error is the transmitter's,
    and its origin moves by ``dT + w x (T_body - T_tx)``."""
    array = stated(SETUP.array, COVARIANCES["correlated"])
    planes = planes_through(array, PATTERNS["paper_occlusion"])
    pose = solve_pose(planes, SETUP.receivers_obj_mm, method="three_point", prior=prior_at_truth())
    assert isinstance(pose, PoseSolution)
    assert set(planes.transmitter[pose.plane_rows].tolist()) == {1}
    C = pose_calibration_covariance(planes, SETUP.receivers_obj_mm, pose, array)
    assert C is not None
    arm = pose.T_obj2glob_mm - array.transmitters[0].T_tx2glob_mm
    carried = np.eye(6)
    carried[3:, :3] = -np.array([[0, -arm[2], arm[1]], [arm[2], 0, -arm[0]], [-arm[1], arm[0], 0]])
    expected = carried @ COVARIANCES["correlated"] @ carried.T
    roots = np.sqrt(np.diag(expected))
    np.testing.assert_allclose(C / np.outer(roots, roots), expected / np.outer(roots, roots),
                               atol=1e-6)  # fmt: skip


@pytest.mark.parametrize("intrinsic", [None, INTRINSIC_COVARIANCE])
def test_point_spread_under_drawn_calibrations_is_the_predicted_one(
    intrinsic: FloatArray | None,
) -> None:
    rng = np.random.default_rng(8)
    errors, covariances = [], []
    for _ in range(DRAWS):
        array = stated(SETUP.array, COVARIANCES["correlated"], rng, intrinsic)
        planes = planes_through(array, [(0, tx, p) for tx in (1, 2) for p in (1, 2)])
        point = locate_point(planes)
        assert isinstance(point, PointSolution), point
        errors.append(point.position_mm - POINTS[0])
        C = point_calibration_covariance(planes, point, array)
        assert C is not None
        covariances.append(C)
    assert abs(mean_nees(errors, covariances) - 3.0) < NEES_SIGMAS * np.sqrt(6 / DRAWS)
    spread = np.std(errors, axis=0)
    np.testing.assert_allclose(spread, np.sqrt(np.diag(np.mean(covariances, axis=0))), rtol=0.17)


def test_a_robust_fit_propagates_through_its_inliers_alone() -> None:
    """A reflected crossing the robust loss sets aside moves nothing: the pose's
    calibration covariance is that of the same fit of the other rows."""
    array = stated(SETUP.array, COVARIANCES["correlated"])
    planes = planes_through(array, PATTERNS["all_by_both"])
    reflected = dataclasses.replace(planes, offsets=planes.offsets.copy())
    reflected.offsets[5] += 5.0  # mm: ~50 sigma off its plane
    pose = solve_pose(reflected, SETUP.receivers_obj_mm, method="all_planes", robust=True)
    assert isinstance(pose, PoseSolution)
    assert pose.outliers.tolist() == [5]
    inliers = np.delete(np.arange(len(planes)), 5)
    clean = solve_pose(planes.select(inliers), SETUP.receivers_obj_mm, method="all_planes")
    assert isinstance(clean, PoseSolution)
    robust_C = pose_calibration_covariance(reflected, SETUP.receivers_obj_mm, pose, array)
    clean_C = pose_calibration_covariance(
        planes.select(inliers), SETUP.receivers_obj_mm, clean, array
    )
    assert robust_C is not None
    assert clean_C is not None
    np.testing.assert_allclose(robust_C, clean_C, rtol=1e-6)
    everything = pose_calibration_covariance(
        planes, SETUP.receivers_obj_mm, dataclasses.replace(pose, plane_rows=np.arange(24)), array
    )
    assert everything is not None
    assert not np.allclose(everything, robust_C, rtol=1e-3)  # the row does count when used


def test_nothing_where_no_transmitter_of_the_rows_states_its_uncertainty() -> None:
    planes = planes_through(stated(SETUP.array), PATTERNS["all_by_both"])
    pose = solve_pose(planes, SETUP.receivers_obj_mm, method="all_planes")
    assert isinstance(pose, PoseSolution)
    assert pose_calibration_covariance(planes, SETUP.receivers_obj_mm, pose, SETUP.array) is None
    # only transmitter 2 states one: a pose of transmitter 1's rows gets none (zeros would
    # read as an exact calibration), one of both transmitters' rows gets 2's share
    first, second = SETUP.array.transmitters
    only_second = TransmitterArray(
        [first, dataclasses.replace(second, extrinsic_covariance=COVARIANCES["independent"])]
    )
    of_first = dataclasses.replace(pose, plane_rows=np.flatnonzero(planes.transmitter == 1))
    unstated = pose_calibration_covariance(planes, SETUP.receivers_obj_mm, of_first, only_second)
    assert unstated is None
    C = pose_calibration_covariance(planes, SETUP.receivers_obj_mm, pose, only_second)
    assert C is not None
    assert np.all(np.diag(C) > 0)
    point = locate_point(planes.select(np.flatnonzero(planes.receiver == 0)))
    assert isinstance(point, PointSolution)
    assert point_calibration_covariance(planes, point, SETUP.array) is None


def test_an_exact_transmitter_adds_nothing_and_one_stated_alone_adds_its_share() -> None:
    """With only transmitter 1's covariance stated, the pose's is the part of both's that
    transmitter 1 gives: both parts sum to the whole (independent errors)."""
    planes = planes_through(stated(SETUP.array), PATTERNS["all_by_both"])
    pose = solve_pose(planes, SETUP.receivers_obj_mm, method="all_planes")
    assert isinstance(pose, PoseSolution)

    def with_stated(covariances: list[FloatArray | None]) -> FloatArray:
        pairs = zip(SETUP.array.transmitters, covariances, strict=True)
        array = TransmitterArray(
            [dataclasses.replace(t, extrinsic_covariance=c) for t, c in pairs]
        )
        C = pose_calibration_covariance(planes, SETUP.receivers_obj_mm, pose, array)
        assert C is not None
        return C

    S = COVARIANCES["correlated"]
    both, first, second = with_stated([S, S]), with_stated([S, None]), with_stated([None, S])
    np.testing.assert_allclose(first + second, both, rtol=1e-9, atol=1e-15)
    assert np.all(np.diag(first) > 0)
    assert np.all(np.diag(second) > 0)
    zero = np.zeros((6, 6))
    np.testing.assert_array_equal(with_stated([zero, zero]), zero)
