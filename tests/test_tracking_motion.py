"""Moving and still targets on the seed paper's setup (emulator physics, 2 arcsec).

Acceptance of issue 8: robot-like moves up to 1000 mm/s and 90 deg/s are
tracked to within 1.5x the static Cramer-Rao bound in position and
orientation, with honest covariances, while the static per-cycle solver errs by
millimetres (or refuses the cycle); a still target gets the static solver's
own poses. bench/motion.py prints the full table per speed.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from tests.tracking_scenes import (
    moves,
    pose_error,
    rms_ratio,
    scenario,
    simulate,
    static_bound,
    track,
)
from wmps_acq.geometry import PlaneSet
from wmps_acq.solvers import Insufficient, PoseSolution, solve_pose
from wmps_acq.solvers.lm import Rows, refine
from wmps_acq.solvers.model import rms_radius
from wmps_acq.tracking import METHOD_TRACK, Tracker, TrackerSettings, TrackResult

#: Chi-square(6) 99.9 % quantile: a published pose further out than this is a lie.
CHI2_6_999 = 22.46


def test_fast_robot_move_is_tracked_within_the_static_bound() -> None:
    run = simulate(scenario(moves(1000.0, 1), 2.9), seed=3)
    records = track(run)
    moving = [r for r in records if r.speed_mm_s > 1.0]
    assert len(moving) >= 60
    assert all(isinstance(r.result.solution, PoseSolution) for r in moving)
    pos, rot = rms_ratio(moving)
    assert pos <= 1.5, pos
    assert rot <= 1.5, rot
    nees = np.array([r.nees for r in moving])
    assert 3.0 <= nees.mean() <= 9.0, nees.mean()
    assert np.mean(nees > CHI2_6_999) <= 0.03
    assert {r.result.solution.method for r in moving} >= {METHOD_TRACK}
    assert all(r.result.source == "track" for r in moving if r.result.solution.method == "track")

    # The static solver on the same cycles (every third): refused as inconsistent with one
    # pose, and its unchecked fit millimetres off.
    p = run.receivers_obj_mm
    static_err, refused = [], 0
    sample = moving[::3]
    for r in sample:
        if not isinstance(solve_pose(r.planes, p), PoseSolution):
            refused += 1
        R0, T0 = run.pose_at(r.t)
        fit = refine(Rows(r.planes, p[r.planes.receiver]), R0[None], T0[None],
                     radius_mm=rms_radius(p))
        static_err.append(float(np.linalg.norm(fit.T[0] - T0)))
    bound = np.sqrt(np.mean([np.trace(static_bound(run, r.planes, r.t)[3:, 3:]) for r in sample]))
    assert refused >= 0.5 * len(sample)
    assert np.sqrt(np.mean(np.square(static_err))) > 20.0 * bound


def test_reported_motion_matches_the_true_velocity_and_rate() -> None:
    run = simulate(scenario(moves(1000.0, 1), 2.9), seed=4)
    records = [r for r in track(run) if r.speed_mm_s > 200.0]
    dv, dw = [], []
    for r in records:
        s, res = r.result.solution, r.result
        assert isinstance(s, PoseSolution)
        assert res.velocity_mm_s is not None
        assert res.angular_rate_deg_s is not None
        v, w = run.velocity_at(s.t_s)
        dv.append(np.linalg.norm(res.velocity_mm_s - v))
        dw.append(np.linalg.norm(np.radians(res.angular_rate_deg_s) - w))
    assert np.sqrt(np.mean(np.square(dv))) < 5.0  # mm/s, at speeds up to 1000 mm/s
    assert np.degrees(np.sqrt(np.mean(np.square(dw)))) < 0.5  # deg/s, at up to 90 deg/s


def test_still_target_gets_the_static_solution() -> None:
    run = simulate(scenario(moves(0.0), 2.0), seed=5)
    records = track(run)
    p = run.receivers_obj_mm
    still = [r for r in records if r.result.still]
    assert len(still) >= 0.95 * len(records)
    reference: PoseSolution | None = None
    for r in still:
        s = r.result.solution
        assert isinstance(s, PoseSolution)
        assert s.method == "all_planes"
        assert r.result.source == "cycle"
        answer = solve_pose(r.planes, p, prior=reference)  # the service without tracking
        assert isinstance(answer, PoseSolution)
        reference = answer
        np.testing.assert_allclose(s.T_obj2glob_mm, reference.T_obj2glob_mm, atol=1e-6)
        np.testing.assert_allclose(s.covariance, reference.covariance, rtol=1e-6)
        assert s.t_s == float(np.mean(r.planes.time_s))  # the contract's instant for a still solve
        assert r.result.velocity_mm_s is not None
        assert np.all(r.result.velocity_mm_s == 0.0)



@pytest.mark.parametrize("ppm", [50.0, 200.0, 1000.0])
def test_a_still_body_under_a_systematic_angle_error_is_not_given_invented_motion(
    ppm: float,
) -> None:
    """Regression: with every measured angle scaled by 1 + ppm (a systematic error of the
    model, as a drifted calibration makes), a still body's crossings misfit any one pose;
    the start fitted the misfit as motion and the tracker published every cycle, at 200 ppm
    2.65 mm RMS off with a covariance of hundredths (NEES median ~1300). Invented motion
    mispredicts the cycles after it, so the moving start is never confirmed: nothing is
    published, and each cycle says why."""
    run = simulate(scenario(moves(0.0), 2.0), seed=5)
    assert all(r.error is not None for r in track(run))  # the true model: every cycle
    k = 1.0 + ppm * 1e-6
    scaled = [replace(c, dt1_s=c.dt1_s * k, dt2_s=c.dt2_s * k) for c in run.cycles]
    records = track(replace(run, cycles=scaled))
    assert len(records) >= 50
    published = [r for r in records if r.error is not None]
    assert not published, [(r.t, r.nees) for r in published]
    for r in records:
        assert isinstance(r.result.solution, Insufficient)
        assert r.result.solution.reason


def test_a_still_track_accumulates_information_and_a_start_from_rest_is_a_manoeuvre() -> None:
    """While still the track is updated with the static poses (not re-solved crossing by
    crossing): it must still fuse them, so that the move that ends the stillness starts
    from a tight track and is caught as a manoeuvre with honest, bound-level errors."""
    run = simulate(scenario(moves(250.0, 1), 1.2), seed=6)
    p = run.receivers_obj_mm
    tracker = Tracker(p, TrackerSettings())
    static_traces: list[float] = []
    track_traces: list[float] = []
    records: list[tuple[PlaneSet, TrackResult]] = []
    for cycle in run.cycles:
        planes = run.planes(cycle)
        result = tracker.step(planes, lambda rows, prior: solve_pose(rows, p, prior=prior))
        records.append((planes, result))
        if result.still and tracker.state is not None:
            assert isinstance(result.solution, PoseSolution)
            static_traces.append(float(np.trace(result.solution.covariance[3:, 3:])))
            track_traces.append(float(np.trace(tracker.state.cov[3:6, 3:6])))
    assert len(static_traces) >= 8
    # after a few still cycles the track knows the position better than one cycle does
    assert track_traces[-1] < 0.5 * static_traces[-1], (track_traces[-1], static_traces[-1])

    first = next(k for k, (_, r) in enumerate(records) if k > 2 and not r.still)
    assert run.speed_at(float(np.mean(records[first][0].time_s))) > 0.0  # no false alarm
    assert records[first][1].manoeuvre
    nees, error2, bound2 = [], [], []
    for planes, r in records[first : first + 15]:
        s = r.solution
        assert isinstance(s, PoseSolution)
        error = pose_error(run, s.R_obj2glob, s.T_obj2glob_mm, s.t_s)[2]
        nees.append(float(error @ np.linalg.solve(s.covariance, error)))
        error2.append(float(error[3:] @ error[3:]))
        bound2.append(float(np.trace(static_bound(run, planes, s.t_s)[3:, 3:])))
    assert np.mean(nees) < 9.0, nees
    assert np.sqrt(np.mean(error2) / np.mean(bound2)) < 1.5
