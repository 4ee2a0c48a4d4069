"""The engine and the payloads carry the stated calibration uncertainty, where it applies.

The uncertainty itself is checked against Monte Carlo truth in
tests/test_solvers_calibration_error.py; here: which poses and points get it, and
that the payloads' 1-sigmas are the covariance's, in the contract's units.
"""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from tests.tracking_scenes import Run, flicker, moves, scenario, simulate
from wmps_acq.config.models import TrackingConfig
from wmps_acq.engine.calibration_memo import CalibrationMemo
from wmps_acq.engine.cycle_planes import PlaneDiscards
from wmps_acq.engine.pose_engine import CycleResult, ObjectModel, PoseEngine
from wmps_acq.geometry import FloatArray, TransmitterArray
from wmps_acq.service.payload_builder import PayloadBuilder
from wmps_acq.solvers import PointSolution, PoseSolution, locate_point, solve_pose
from wmps_acq.solvers.calibration_error import pose_calibration_covariance

IDS = tuple(f"1:{c}" for c in range(1, 7))
#: 1 arcsec about each axis and 0.01 mm along each: a good calibration.
STD = np.array([*np.radians([1 / 3600] * 3), 0.01, 0.01, 0.01])
CALIBRATION_KEYS = {
    "calibration_std_position_mm", "calibration_std_rotation_deg", "calibration_covariance"
}  # fmt: skip


@pytest.fixture(scope="module")
def moving() -> Run:
    return simulate(scenario(moves(1000.0, 1), 2.85), seed=8)


def stated(array: TransmitterArray) -> TransmitterArray:
    covariance = np.diag(STD**2)
    return TransmitterArray(
        [dataclasses.replace(t, extrinsic_covariance=covariance) for t in array.transmitters]
    )


def poses(run: Run, array: TransmitterArray, method: str = "auto") -> list[CycleResult]:
    engine = PoseEngine(
        array, [ObjectModel("target", run.receivers_obj_mm, IDS)], method=method,
        sigma_theta_rad=run.sigma_theta_rad, tracking=TrackingConfig(),
    )  # fmt: skip
    return [engine.solve_object("target", k, c) for k, c in enumerate(run.cycles)]


def test_static_and_track_poses_carry_it_in_the_contracts_units(moving: Run) -> None:
    builder = PayloadBuilder("run1", {"target": IDS})
    sources: dict[str, int] = {}
    for result in poses(moving, stated(moving.array)):
        payload = builder.pose(result)
        if payload is None:
            continue
        C = result.calibration_covariance
        assert C is not None, (result.source, payload.n_planes)  # every cycle fixes a pose
        sources[result.source] = sources.get(result.source, 0) + 1
        std = np.sqrt(np.diag(C))
        np.testing.assert_allclose(payload.calibration_std_position_mm or (), std[3:])
        np.testing.assert_allclose(
            payload.calibration_std_rotation_deg or (), np.degrees(std[:3])
        )
        assert json.loads(payload.to_json()).keys() >= CALIBRATION_KEYS
        # ~4 m away, 1 arcsec is ~0.02 mm; with 0.01 mm more, a few hundredths in all
        assert 0.003 < float(np.linalg.norm(std[3:])) < 0.1
    assert sources.get("cycle", 0) >= 5
    assert sources.get("track", 0) >= 20


def test_a_track_only_pose_carries_none(moving: Run) -> None:
    """Under flickering occlusion (3-5 of 24 planes a cycle) the track publishes poses its
    cycles' rows do not fix alone: the sensitivity of such a fit does not exist."""
    run = simulate(scenario(moves(500.0, 1), 2.85), seed=9, visibility=flicker(0.5, 2.5, 3, 5, 9))
    track_only = determined = 0
    for result in poses(run, stated(run.array)):
        s = result.solution
        if not isinstance(s, PoseSolution):
            continue
        if s.n_planes < 6:  # fewer planes than unknowns: certainly track-only
            assert result.source == "track"
            assert result.calibration_covariance is None
            track_only += 1
        elif result.calibration_covariance is not None:
            determined += 1
    assert track_only >= 10
    assert determined >= 10


def test_nothing_without_a_stated_std(moving: Run) -> None:
    builder = PayloadBuilder("run1", {"target": IDS})
    for method in ("auto", "conventional"):
        results = poses(moving, moving.array, method)
        assert any(isinstance(r.solution, PoseSolution) for r in results)
        for result in results:
            assert result.calibration_covariance is None
            payload = builder.pose(result)
            if payload is not None:
                assert not CALIBRATION_KEYS & json.loads(payload.to_json()).keys()


@pytest.mark.parametrize("method", ["conventional", "six_point"])
def test_a_paper_methods_poses_carry_their_own(moving: Run, method: str) -> None:
    """Each paper method's pose carries the covariance of its own response to its rows
    (Monte Carlo truth in tests/test_solvers_calibration_error.py), not the all-planes
    fit's: the conventional method weighs each located point as a whole, the others
    weigh every plane alike."""
    builder = PayloadBuilder("run1", {"target": IDS})
    array = stated(moving.array)
    methods: dict[str, int] = {}
    differs = 0
    for result, cycle in zip(poses(moving, array, method), moving.cycles, strict=True):
        s = result.solution
        if not isinstance(s, PoseSolution):
            continue
        methods[s.method] = methods.get(s.method, 0) + 1
        C = result.calibration_covariance
        assert C is not None, s.method
        payload = builder.pose(result)
        assert payload is not None
        assert json.loads(payload.to_json()).keys() >= CALIBRATION_KEYS
        assert 0.003 < float(np.linalg.norm(np.sqrt(np.diag(C))[3:])) < 0.1
        as_fit = dataclasses.replace(s, row_sensitivity=None)  # the fit's response, at s
        least_squares = pose_calibration_covariance(
            moving.planes(cycle), moving.receivers_obj_mm, as_fit, array
        )
        assert least_squares is not None
        differs += _agree(C, least_squares) > 1e-3
    assert methods.get(method, 0) >= 20, methods
    assert differs >= 20


def test_a_located_point_carries_its_1_sigmas(moving: Run) -> None:
    planes = moving.planes(moving.cycles[0])
    own = planes.select(np.flatnonzero(planes.receiver == 0))
    point = locate_point(own)
    assert isinstance(point, PointSolution)
    C: FloatArray = np.diag([4e-4, 9e-4, 1e-4])
    result = CycleResult("probe", 0, point, PlaneDiscards(), calibration_covariance=C)
    payload = PayloadBuilder("run1", {}).point(result)
    assert payload is not None
    assert payload.calibration_std_mm == pytest.approx((0.02, 0.03, 0.01))
    unstated = dataclasses.replace(result, calibration_covariance=None)
    bare = PayloadBuilder("run1", {}).point(unstated)
    assert bare is not None
    assert "calibration_std_mm" not in json.loads(bare.to_json())


def _agree(C: FloatArray, fresh: FloatArray) -> float:
    """Largest difference of two covariances in units of their roots (unit-free)."""
    roots = np.sqrt(np.diag(fresh))
    return float(np.max(np.abs(C - fresh) / np.outer(roots, roots)))


@pytest.mark.parametrize(("speed_mm_s", "computed_share"), [(0.0, (0.0, 0.1)), (30.0, (0.2, 1.0))])
def test_a_still_body_reuses_its_calibration_covariance(
    speed_mm_s: float, computed_share: tuple[float, float]
) -> None:
    """Still, the rows take a few patterns (transmitter 2's 35 rev/s give a 30 Hz cycle one
    revolution or two) and the pose moves by its noise only: after the first of each
    pattern the covariance is reused (measured: computed twice in 84 cycles). Moving at
    30 mm/s (a receiver 1 mm further every cycle or so) it is computed again as the body
    leaves `REUSE_MM` (23 times in 62 cycles). Either way it is what a fresh computation
    gives to 0.5 % (measured 0.10-0.15 %: the cycles' own noise moves it that much)."""
    run = simulate(scenario(moves(speed_mm_s, 1), 2.85), seed=3)
    array = stated(run.array)
    memo = CalibrationMemo(array, run.receivers_obj_mm)
    posed = 0
    for cycle in run.cycles:
        planes = run.planes(cycle)
        pose = solve_pose(planes, run.receivers_obj_mm, method="all_planes")
        if not isinstance(pose, PoseSolution):
            continue
        C = memo.covariance(planes, pose)
        fresh = pose_calibration_covariance(planes, run.receivers_obj_mm, pose, array)
        assert C is not None
        assert fresh is not None
        assert _agree(C, fresh) < 5e-3
        posed += 1
    assert posed >= 60
    low, high = computed_share
    assert low * posed <= memo.computed <= high * posed
