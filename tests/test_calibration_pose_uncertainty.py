"""What the calibration says of its own uncertainty is what a pose measured with it gets.

Thirty generated scale-bar sessions of four transmitters (independent noise
draws, tests/test_calibration_generator.py) are each calibrated; a plate of the
seed setup's six receivers at the volume's centre is then measured from exact
scan angles with each estimated calibration, so its pose error is the
calibration's alone. Over the sessions that error must be what the pose's
calibration covariance predicts from the bundle's joint covariance, which the
calibration file carries as ``[extrinsic_covariance]``; the 1-sigmas alone (all
an uncorrelated statement has) would not be.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from tests.exact_crossings import exact_angles, full_visibility
from tests.seed_setup import load_seed_setup
from tests.test_calibration_generator import Scene, make_scene, volume_rms_mm
from wmps_acq.calibration import calibrate
from wmps_acq.calibration.bundle import BundleResult, _Adjustment
from wmps_acq.calibration.model import Intrinsics
from wmps_acq.calibration.report import format_report
from wmps_acq.geometry import (
    FloatArray,
    PlaneSet,
    Transmitter,
    TransmitterArray,
    intrinsic_directions,
)
from wmps_acq.solvers import PoseSolution, solve_pose
from wmps_acq.solvers.calibration_error import _derivatives, pose_calibration_covariance

SESSIONS = 30
RECEIVERS = load_seed_setup().receivers_obj_mm
R_PLATE = Rotation.from_euler("z", 30.0, degrees=True).as_matrix()
#: Mean of SESSIONS squared Mahalanobis distances (6 dof): 1-sigma sqrt(12 / 30) = 0.63.
NEES_BOUNDS = (6.0 - 3 * 0.63, 6.0 + 4 * 0.63)  # a bundle's covariance is a little optimistic


def _array(
    result: BundleResult, joint: FloatArray | None, own: FloatArray | None
) -> TransmitterArray:
    """The calibration's transmitters with its joint covariance, or each with its own."""
    intrinsics = result.intrinsics
    return TransmitterArray(
        [
            Transmitter(
                id=int(intrinsics.ids[k]), n1=intrinsics.normals[k, 0],
                n2=intrinsics.normals[k, 1], delta_d_mm=float(intrinsics.delta_d_mm[k]),
                R_tx2glob=result.R[k], T_tx2glob_mm=result.T[k],
                extrinsic_covariance=None if own is None else own[k],
            )
            for k in range(len(result.R))
        ],
        None if joint is None else (intrinsics.ids.tolist(), joint),
    )  # fmt: skip


def _measured(
    array: TransmitterArray, theta: FloatArray, visibility: list[tuple[int, int, int]]
) -> tuple[PoseSolution, FloatArray]:
    """The plate's pose from the true angles with ``array``'s calibration, and its
    calibration covariance."""
    tx_rows = np.array([array.index_of(tx) for _, tx, _ in visibility])
    normals, offsets, tangents, pivots = array.planes(
        tx_rows, np.array([p - 1 for _, _, p in visibility]), theta
    )
    n = len(visibility)
    planes = PlaneSet(
        normals, offsets, tangents, pivots,
        receiver=np.array([r for r, _, _ in visibility]),
        transmitter=np.array([tx for _, tx, _ in visibility]),
        plane=np.array([p for _, _, p in visibility]),
        time_s=np.zeros(n), sigma_theta_rad=np.full(n, 1e-4),
    )  # fmt: skip
    pose = solve_pose(planes, RECEIVERS, method="all_planes")
    assert isinstance(pose, PoseSolution), pose
    covariance = pose_calibration_covariance(planes, RECEIVERS, pose, array)
    assert covariance is not None
    return pose, covariance


def _plate_angles(
    scene: Scene, result: BundleResult
) -> tuple[FloatArray, list[tuple[int, int, int]], FloatArray]:
    """The plate at the volume's centre in the calibration's gauge: the true scan angles
    of its receivers, which transmitter sees which, and its true position."""
    R_gauge, T_gauge = scene.truth_in_gauge()
    truth = replace(result, R=R_gauge, T=T_gauge, intrinsics=scene.problem.intrinsics)
    ref = scene.problem.reference
    centre = (np.array([0.0, 0.0, 1000.0]) - scene.T_true[ref]) @ scene.R_true[ref]
    T_plate = centre - R_PLATE @ RECEIVERS.mean(axis=0)
    visibility = full_visibility(len(RECEIVERS), result.intrinsics.ids.tolist())
    theta = exact_angles(_array(truth, None, None), RECEIVERS @ R_PLATE.T + T_plate, visibility)
    return theta, visibility, T_plate


def _error(pose: PoseSolution, T_plate: FloatArray) -> FloatArray:
    w = Rotation.from_matrix(pose.R_obj2glob @ R_PLATE.T).as_rotvec()
    return np.concatenate([w, pose.T_obj2glob_mm - T_plate])


def _mean_nees(errors: FloatArray, covariances: list[FloatArray]) -> float:
    pairs = zip(errors, covariances, strict=True)
    return float(np.mean([e @ np.linalg.solve(C, e) for e, C in pairs]))


@pytest.fixture(scope="module")
def sessions() -> tuple[FloatArray, list[FloatArray], list[FloatArray]]:
    """Per session: the pose error (w, dT), and its predicted calibration covariance from
    the joint covariance and from the 1-sigmas alone."""
    errors, joint, sigmas = [], [], []
    for seed in range(SESSIONS):
        scene = make_scene(n_tx=4, n_positions=100, seed=100 + seed)
        result = calibrate(scene.problem).result
        theta, visibility, T_plate = _plate_angles(scene, result)
        pose, with_joint = _measured(_array(result, result.extrinsic_covariance, None), theta,
                                     visibility)  # fmt: skip
        diagonal = np.stack([np.diag(np.diag(c)) for c in result.covariance])
        _, with_sigmas = _measured(_array(result, None, diagonal), theta, visibility)
        errors.append(_error(pose, T_plate))
        joint.append(with_joint)
        sigmas.append(with_sigmas)
    return np.array(errors), joint, sigmas


def test_the_joint_covariance_predicts_the_pose_errors(
    sessions: tuple[FloatArray, list[FloatArray], list[FloatArray]],
) -> None:
    errors, joint, _ = sessions
    assert NEES_BOUNDS[0] < _mean_nees(errors, joint) < NEES_BOUNDS[1]
    spread = np.sqrt(np.mean(errors**2, axis=0))
    predicted = np.sqrt(np.mean([np.diag(C) for C in joint], axis=0))
    # each within 3 of its sampling 1-sigmas (1 / sqrt(2 SESSIONS), 13 %) and the optimism
    np.testing.assert_allclose(spread, predicted, rtol=0.45)


def test_the_1_sigmas_alone_overstate_the_position_error(
    sessions: tuple[FloatArray, list[FloatArray], list[FloatArray]],
) -> None:
    """Why the file carries the covariance: uncorrelated, the bundle's 1-sigmas say a
    position error 2-5x the one the calibration leaves in the volume."""
    errors, _, sigmas = sessions
    spread = np.sqrt(np.mean(errors[:, 3:] ** 2, axis=0))
    predicted = np.sqrt(np.mean([np.diag(C)[3:] for C in sigmas], axis=0))
    assert np.all(predicted > 1.8 * spread)


def test_the_reported_volume_uncertainty_is_the_volumes_error() -> None:
    """The report's 1-sigma of a point located where the bar went, against the error the
    calibration actually leaves over a grid filling the volume (exact angles, estimated
    against true extrinsics), pooled over twelve two-transmitter sessions. Measured:
    0.0169 mm predicted against 0.0195 mm (the grid's corners lie beyond the bar's
    reach); with four transmitters 0.0096 against 0.0111."""
    predicted, actual = [], []
    for seed in range(12):
        scene = make_scene(n_tx=2, n_positions=100, seed=200 + seed)
        cal = calibrate(scene.problem)
        R_gauge, T_gauge = scene.truth_in_gauge()
        actual.append(volume_rms_mm(
            scene.problem.intrinsics, scene.R_true, scene.T_true, R_gauge, T_gauge,
            cal.result.R, cal.result.T,
        ))  # fmt: skip
        volume = cal.report.volume
        assert volume.std_mm.size == 200  # every bar end located
        predicted.append(float(np.sqrt(np.mean(volume.std_mm**2))))
    ratio = np.sqrt(np.mean(np.square(predicted)) / np.mean(np.square(actual)))
    assert 0.7 < ratio < 1.3
    assert "calibration 1-sigma of a point located where the bar went (200 points" in (
        format_report(cal.report)
    )


def _measured_twice(
    array: TransmitterArray,
    other: TransmitterArray,
    theta: FloatArray,
    visibility: list[tuple[int, int, int]],
    T_plate: FloatArray,
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """The plate's pose error with ``array``'s calibration, and its calibration covariance
    from ``array``'s uncertainty and from ``other``'s (the same extrinsics)."""
    pose, covariance = _measured(array, theta, visibility)
    _, other_covariance = _measured(other, theta, visibility)
    return _error(pose, T_plate), covariance, other_covariance


def _assert_predicted_by_the_first(
    sessions: list[tuple[FloatArray, FloatArray, FloatArray]],
) -> None:
    """Over the sessions' `_measured_twice`, the errors' NEES under the first covariance is
    a calibration's, under the second far above it."""
    errors = np.array([error for error, _, _ in sessions])
    assert NEES_BOUNDS[0] < _mean_nees(errors, [C for _, C, _ in sessions]) < NEES_BOUNDS[1]
    assert _mean_nees(errors, [C for _, _, C in sessions]) > 2 * NEES_BOUNDS[1]


def test_refined_intrinsics_count_with_their_correlation() -> None:
    """Sessions of three transmitters calibrated with ``--refine-intrinsics``: the plate
    measured with each refined calibration (extrinsics and intrinsics) misses by what
    the joint covariance of both predicts (the file's ``parameters =
    "extrinsics+intrinsics"``); the extrinsics' part alone understates it. Measured over
    80 sessions: NEES 6.06 with both, 35.8 with the extrinsics' alone (4 transmitters
    6.24 and 11.5; 2 transmitters 5.89, and the extrinsics' alone near singular); the
    refined intrinsics leave 0.10-0.14 mm of position error, where the exact ones
    leave ~0.005 (refine only intrinsics known to be off: docs/calibration.md)."""
    sessions = []
    for seed in range(SESSIONS):
        scene = make_scene(n_tx=3, n_positions=100, seed=100 + seed)
        result = calibrate(scene.problem, refine_intrinsics=True).result
        assert result.calibration_covariance is not None
        refined = result.intrinsics
        sessions.append(_measured_twice(  # both, then the extrinsics' part alone
            refined.with_extrinsics(result.R, result.T, result.calibration_covariance),
            refined.with_extrinsics(result.R, result.T, result.extrinsic_covariance),
            *_plate_angles(scene, result),
        ))  # fmt: skip
    _assert_predicted_by_the_first(sessions)


def test_intrinsics_held_uncertain_are_considered() -> None:
    """Sessions whose configured intrinsics are off by a draw from their stated 1-sigma
    (3 arcsec, 0.01 mm: a maker's certificate), calibrated with them held: the
    extrinsics absorb part of each error, and the covariance with that absorption
    (`bundle._intrinsic_response`) predicts the plate's errors; the stated intrinsics
    taken as independent of the extrinsics do not. Measured over 80 sessions: NEES 5.89 against
    37.0 (4 transmitters 5.58 and 36.4, 2 transmitters 5.45 and 20.2)."""
    std = np.array([*np.radians([3.0 / 3600] * 3), 0.01])
    rng = np.random.default_rng(0)
    sessions = []
    for seed in range(SESSIONS):
        scene = make_scene(n_tx=3, n_positions=100, seed=300 + seed)
        true = scene.problem.intrinsics
        b = intrinsic_directions(true.normals)
        a = rng.normal(size=(3, 4)) * std
        normals = true.normals.copy()  # turned along n1 tilt, n2 tilt, n2 azimuth
        normals[:, 0] = true.normals[:, 0] + a[:, 0:1] * b[:, 0]
        normals[:, 1] = true.normals[:, 1] + a[:, 1:2] * b[:, 1] + a[:, 2:3] * b[:, 2]
        normals /= np.linalg.norm(normals, axis=-1, keepdims=True)
        configured = Intrinsics(true.ids, normals, true.delta_d_mm + a[:, 3])
        held = [np.diag(std**2)] * 3  # each transmitter's certificate
        problem = replace(scene.problem, intrinsics=configured)
        result = calibrate(problem).result
        assert result.intrinsic_response is not None
        sessions.append(_measured_twice(  # considered, then taken as independent
            configured.with_extrinsics(result.R, result.T, result.extrinsic_covariance, held,
                                       result.intrinsic_response),
            configured.with_extrinsics(result.R, result.T, result.extrinsic_covariance, held),
            *_plate_angles(scene, result),
        ))  # fmt: skip
    _assert_predicted_by_the_first(sessions)


def test_the_services_derivatives_are_the_adjustments() -> None:
    """The service's derivatives of a row by its transmitter's ten parameters
    (`calibration_error`) are the bundle adjustment's own Jacobian (divided by its row
    scale), at a refined session's solution: the two parametrisations are one."""
    scene = make_scene(n_tx=3, n_positions=60, seed=101)
    result = calibrate(scene.problem, refine_intrinsics=True).result
    problem = replace(scene.problem, intrinsics=result.intrinsics)  # refined: a = 0 there
    adjustment = _Adjustment(problem, result.R, True, result.points)
    x = adjustment.pack(result.T, result.points, np.zeros((3, 4)))
    J = adjustment.jacobian(x).toarray()
    e = adjustment.evaluate(x)
    c, rows = problem.crossings, adjustment.rows
    k = c.transmitter[rows]
    bundle = np.zeros((len(rows), 10))
    free = adjustment.tx_col[k] >= 0
    bundle[free, :6] = np.take_along_axis(
        J[: len(rows)][free], adjustment.tx_col[k][free][:, None] + np.arange(6), 1
    )
    bundle[:, 6:] = np.take_along_axis(
        J[: len(rows)], adjustment.intr_col[k][:, None] + np.arange(4), 1
    )
    bundle *= (e["g"] * c.sigma_theta[rows])[:, None]  # the row scale out
    array = result.intrinsics.with_extrinsics(result.R, result.T, result.calibration_covariance)
    normals, offsets, tangents, pivots = array.planes(c.transmitter[rows], c.plane[rows],
                                                      c.theta[rows])  # fmt: skip
    n = len(rows)
    planes = PlaneSet(
        normals, offsets, tangents, pivots, receiver=c.point[rows],
        transmitter=array.ids[c.transmitter[rows]], plane=c.plane[rows] + 1,
        time_s=np.zeros(n), sigma_theta_rad=np.full(n, 1e-5),
    )  # fmt: skip
    _, service = _derivatives(planes, result.points[c.point[rows]], array)
    scale = np.abs(bundle).max(axis=0)
    scale[:6] = np.where(scale[:6] > 0, scale[:6], 1.0)
    assert float((np.abs(service - bundle)[free] / scale).max()) < 1e-9
    assert float((np.abs(service[:, 6:] - bundle[:, 6:]) / scale[6:]).max()) < 1e-9
