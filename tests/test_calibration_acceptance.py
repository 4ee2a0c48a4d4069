"""Issue 7 acceptance on generated scale-bar sessions (2, 3, 4 transmitters; 50-200 bar
positions; 2 arcsec noise): recovered extrinsics within their stated uncertainty, points
measured with them within 0.05 mm of those measured with the truth, degenerate sessions
refused with a message that says what is missing."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from tests.test_calibration_generator import (
    ARCSEC,
    CENTRE,
    HALF,
    Scene,
    make_scene,
    observe,
    volume_rms_mm,
)
from wmps_acq.calibration import Calibration, calibrate
from wmps_acq.errors import CalibrationError
from wmps_acq.geometry import PlaneSet, Transmitter, TransmitterArray
from wmps_acq.solvers import PoseSolution, solve_pose

ACCEPTED_RMS_MM = 0.05


def normalised_errors(scene: Scene, cal: Calibration) -> np.ndarray:
    """(estimate - truth) / sigma of every free extrinsic parameter, in the gauge frame."""
    R_true, T_true = scene.truth_in_gauge()
    out = []
    for k in range(len(R_true)):
        std = np.sqrt(np.diag(cal.result.covariance[k]))
        if std[0] == 0.0:
            continue  # the fixed reference
        w = Rotation.from_matrix(cal.result.R[k] @ R_true[k].T).as_rotvec()
        out.append(np.concatenate([w, cal.result.T[k] - T_true[k]]) / std)
    return np.concatenate(out)


def scene_rms_mm(scene: Scene, cal: Calibration) -> float:
    """`volume_rms_mm` of a generated scene, in its gauge frame."""
    return volume_rms_mm(scene.problem.intrinsics, scene.R_true, scene.T_true,
                         *scene.truth_in_gauge(), cal.result.R, cal.result.T)


@pytest.mark.parametrize(("n_tx", "n_positions"), [(2, 50), (3, 100), (4, 200)])
def test_extrinsics_within_stated_uncertainty_and_volume_within_0_05_mm(
    n_tx: int, n_positions: int
) -> None:
    z, rms = [], []
    for seed in range(4):
        scene = make_scene(n_tx=n_tx, n_positions=n_positions, seed=seed)
        cal = calibrate(scene.problem)
        z.append(normalised_errors(scene, cal))
        rms.append(scene_rms_mm(scene, cal))
        assert cal.report.sigma0 == pytest.approx(1.0, abs=0.2)
    z_all = np.concatenate(z)
    assert np.max(np.abs(z_all)) < 4.5
    # Pooled over 4 sessions (24 to 72 parameters): the mean square is ~1 when the
    # stated sigmas are right (0.4..1.8 covers a 3-sigma chi-square spread for 24).
    assert 0.4 < np.mean(z_all**2) < 1.8
    assert max(rms) < ACCEPTED_RMS_MM


def test_control_points_fix_the_global_frame_directly() -> None:
    z, rms = [], []
    for seed in range(4):
        scene = make_scene(n_tx=3, n_positions=60, n_control=6, seed=seed)
        cal = calibrate(scene.problem)
        z.append(normalised_errors(scene, cal))  # every transmitter is free here
        rms.append(scene_rms_mm(scene, cal))
    z_all = np.concatenate(z)
    assert z_all.size == 4 * 3 * 6
    assert np.max(np.abs(z_all)) < 4.5
    assert 0.4 < np.mean(z_all**2) < 1.8
    assert max(rms) < ACCEPTED_RMS_MM


def test_outlier_crossings_are_rejected_and_reported() -> None:
    scene = make_scene(n_tx=3, n_positions=80, seed=5)
    c = scene.problem.crossings
    rng = np.random.default_rng(5)
    bad = rng.choice(len(c), size=len(c) // 100, replace=False)
    theta = c.theta.copy()
    theta[bad] += rng.choice([-1, 1], size=bad.size) * np.radians(0.05)  # 180 arcsec
    problem = dataclasses.replace(scene.problem, crossings=dataclasses.replace(c, theta=theta))
    cal = calibrate(problem)
    assert set(np.flatnonzero(~cal.result.used)) == set(bad.tolist())
    assert sum(s.n_outliers for s in cal.report.transmitters) == bad.size
    assert scene_rms_mm(scene, cal) < ACCEPTED_RMS_MM
    assert cal.report.sigma0 == pytest.approx(1.0, abs=0.1)


def _with_offsets(scene: Scene, rows: np.ndarray, offset_deg: float) -> Calibration:
    """Calibrate the scene with the crossings ``rows`` off by ``offset_deg`` (reflections)."""
    c = scene.problem.crossings
    theta = c.theta.copy()
    theta[rows] += np.radians(offset_deg)
    return calibrate(dataclasses.replace(scene.problem,
                                         crossings=dataclasses.replace(c, theta=theta)))


@pytest.mark.parametrize("seed", [0, 2])
def test_one_reflected_crossing_is_rejected_not_fatal(seed: int) -> None:
    # Two transmitters: 4 crossings per bar end. The robust stage, stopped early, left one
    # 0.2-degree crossing smeared over ~140 good ones, rejected them all and refused the
    # session as singular.
    scene = make_scene(n_tx=2, n_positions=50, seed=seed)
    bad = np.random.default_rng(seed).integers(len(scene.problem.crossings))
    cal = _with_offsets(scene, np.array([bad]), 0.2)
    assert not cal.result.used[bad]
    assert np.count_nonzero(~cal.result.used) <= 4  # at most the crossings of its bar end
    assert np.max(np.abs(normalised_errors(scene, cal))) < 4.5
    assert scene_rms_mm(scene, cal) < ACCEPTED_RMS_MM


def test_bar_end_left_undetermined_by_rejection_is_dropped_with_its_bar() -> None:
    # Three of the four crossings of bar end 7 reflected: no plane set of that bar position
    # is trustworthy. It is dropped (its crossings rejected), not the whole session.
    scene = make_scene(n_tx=2, n_positions=50, seed=3)
    c = scene.problem.crossings
    cal = _with_offsets(scene, np.flatnonzero(c.point == 7)[:3], 0.5)
    dropped = np.unique(c.point[~cal.result.used])
    assert 7 in dropped
    assert set(dropped) <= {6, 7}  # bar position 3 only
    assert np.all(np.isnan(cal.result.points[dropped]))
    assert cal.report.bar.errors_mm.size == 49
    assert np.max(np.abs(normalised_errors(scene, cal))) < 4.5
    assert scene_rms_mm(scene, cal) < ACCEPTED_RMS_MM


def test_transmitter_sharing_no_view_with_the_reference_is_chained() -> None:
    # Bar positions 0..29 are seen by transmitters 0 and 1 only, 30..59 by 1 and 2 only.
    scene = make_scene(n_tx=3, n_positions=60, seed=2)
    c = scene.problem.crossings
    first_half = c.point < 60
    keep = (first_half & (c.transmitter != 2)) | (~first_half & (c.transmitter != 0))
    problem = dataclasses.replace(scene.problem, crossings=c.select(keep))
    cal = calibrate(problem)
    assert np.max(np.abs(normalised_errors(scene, cal))) < 4.5
    assert scene_rms_mm(scene, cal) < 2 * ACCEPTED_RMS_MM  # half the data per transmitter


def test_refined_intrinsics_recover_a_wrong_delta_d() -> None:
    scene = make_scene(n_tx=3, n_positions=150, seed=7)
    intr = scene.problem.intrinsics
    wrong = dataclasses.replace(intr, delta_d_mm=intr.delta_d_mm + np.array([0.0, 0.6, -0.6]))
    problem = dataclasses.replace(scene.problem, intrinsics=wrong)
    fixed = calibrate(problem)
    refined = calibrate(problem, refine_intrinsics=True)
    assert refined.result.intrinsic_std is not None
    error = refined.result.intrinsics.delta_d_mm - intr.delta_d_mm
    z = error / refined.result.intrinsic_std[:, 3]
    assert np.max(np.abs(z)) < 4.5
    assert refined.report.sigma0 < fixed.report.sigma0


def test_bar_never_rotated_is_refused_with_what_is_missing() -> None:
    scene = make_scene(n_tx=3, n_positions=50, rotate_bar=False)
    with pytest.raises(CalibrationError, match="bar was never rotated"):
        calibrate(scene.problem)


def test_transmitter_that_never_saw_the_bar_is_named() -> None:
    scene = make_scene(n_tx=3, n_positions=50, blind=2)
    with pytest.raises(CalibrationError, match="transmitter 3 never saw the bar"):
        calibrate(scene.problem)


def test_a_reference_that_never_saw_the_bar_is_named() -> None:
    """The message blamed the transmitters that did see the bar (each 'shares at most 0
    bearings with the located transmitters [1]'); the one missing is the reference."""
    scene = make_scene(n_tx=3, n_positions=50, blind=0)
    with pytest.raises(CalibrationError, match="reference transmitter 1 never saw the bar"):
        calibrate(scene.problem)


def test_too_few_bar_positions_are_refused() -> None:
    scene = make_scene(n_tx=2, n_positions=8)
    with pytest.raises(CalibrationError, match="bar positions"):
        calibrate(scene.problem)


def test_bar_length_in_metres_is_refused() -> None:
    # 1.2 typed for the 1200 mm bar: every length a thousand times too small. The
    # adjustment fitted that with a few hundred rejected crossings and wrote it.
    scene = make_scene(n_tx=3, n_positions=50)
    problem = dataclasses.replace(scene.problem, bar_length_mm=scene.problem.bar_length_mm / 1000)
    with pytest.raises(CalibrationError, match="must be given in millimetres"):
        calibrate(problem)


def test_thin_coverage_is_warned_about() -> None:
    # A level bar moved over a table: every end within +-200 mm of one height.
    slab = np.array([1200.0, 1200.0, 200.0])
    scene = make_scene(n_tx=3, n_positions=60, centre_half=slab, horizontal_bar=True)
    cal = calibrate(scene.problem)
    assert any("coverage is thin" in w and "extrapolated" in w for w in cal.report.warnings)
    assert any("parallel to one plane" in w for w in cal.report.warnings)
    full = calibrate(make_scene(n_tx=3, n_positions=60).problem)
    assert not full.report.warnings


def test_bar_kept_level_at_one_height_is_refused_as_planar() -> None:
    flat = np.array([1200.0, 1200.0, 0.0])
    scene = make_scene(n_tx=3, n_positions=60, centre_half=flat, horizontal_bar=True)
    with pytest.raises(CalibrationError, match=r"transmitters 1 and .*one plane"):
        calibrate(scene.problem)


#: The seed paper's six target receivers (object frame, mm; Liu et al. 2013, Sec. 4.1).
TARGET_MM = np.array([[0.0, 0.0, 0.0], [74.8157, 207.2429, 0.0], [164.0845, 373.3444, -79.7140],
                      [0.0, 541.1090, 0.0], [-159.2863, 374.0375, -75.4929],
                      [-76.0836, 203.9495, 0.0808]])


def target_pose(scene: Scene, R: np.ndarray, T: np.ndarray, R_obj: np.ndarray,
                T_obj: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The seed paper's target at a true global pose, solved by the service's pose solver
    with transmitters (R, T) in the gauge frame; returns its pose in the gauge frame."""
    intr = scene.problem.intrinsics
    points = TARGET_MM @ R_obj.T + T_obj
    receiver, tx, plane, theta = observe(intr, scene.R_true, scene.T_true, points)
    array = TransmitterArray([
        Transmitter(int(intr.ids[k]), intr.normals[k, 0], intr.normals[k, 1],
                    float(intr.delta_d_mm[k]), R[k], T[k]) for k in range(len(intr))
    ])
    n, d, tangents, pivots = array.planes(tx, plane, theta)
    planes = PlaneSet(n, d, tangents, pivots, receiver, tx, plane + 1, np.zeros(len(d)),
                      np.full(len(d), 2.0 * ARCSEC))
    pose = solve_pose(planes, TARGET_MM, method="all_planes")
    assert isinstance(pose, PoseSolution)
    return pose.R_obj2glob, pose.T_obj2glob_mm


def test_poses_measured_with_the_calibration_match_those_with_the_truth() -> None:
    scene = make_scene(n_tx=3, n_positions=100, seed=8)
    cal = calibrate(scene.problem)
    R_gauge, T_gauge = scene.truth_in_gauge()
    rng = np.random.default_rng(8)
    position_diff, angle_diff = [], []
    for _ in range(10):
        R_obj = Rotation.from_rotvec(rng.normal(scale=0.5, size=3)).as_matrix()
        T_obj = CENTRE + rng.uniform(-1, 1, 3) * (HALF - 400.0)
        R_a, T_a = target_pose(scene, cal.result.R, cal.result.T, R_obj, T_obj)
        R_b, T_b = target_pose(scene, R_gauge, T_gauge, R_obj, T_obj)
        position_diff.append(np.linalg.norm(T_a - T_b))
        angle_diff.append(np.linalg.norm(Rotation.from_matrix(R_a @ R_b.T).as_rotvec()))
    assert np.sqrt(np.mean(np.square(position_diff))) < ACCEPTED_RMS_MM
    assert np.degrees(max(angle_diff)) < 0.002  # 7 arcsec over the 0.5 m target


def test_report_bar_lengths_are_unbiased_and_residuals_match_the_noise() -> None:
    scene = make_scene(n_tx=4, n_positions=120, seed=9)
    report = calibrate(scene.problem).report
    bar = report.bar
    assert bar.errors_mm.size == 120
    assert abs(bar.mean_mm) < 4 * bar.rms_mm / np.sqrt(120)  # the scale is unbiased
    assert bar.rms_mm < 0.05
    assert bar.p95_abs_mm <= bar.max_abs_mm
    for stats in report.transmitters:
        # 2 arcsec noise; the fit absorbs 3 of every 8 degrees of freedom per point.
        assert 1.2 < stats.rms_arcsec < 2.2
        assert stats.n_crossings == 2 * 2 * 120
