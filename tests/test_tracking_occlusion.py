"""Occlusion while moving: the track bridges cycles that cannot fix a pose alone.

Acceptance of issue 8: an occlusion leaving 3-5 planes per cycle for 2 s while
the target moves: the track holds, publishing track-only poses whose
covariance covers the true error (NEES consistent with chi-square, 6 dof)
whenever that covariance is within the configured bound; a pattern that leaves
a pose direction unobserved for long makes the tracker refuse rather than guess,
and it recovers when the planes return.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from numpy.typing import NDArray

from tests.tracking_scenes import Record, flicker, moves, scenario, simulate, track
from wmps_acq.geometry import FloatArray, IntArray
from wmps_acq.solvers import Insufficient, PoseSolution
from wmps_acq.tracking import TrackerSettings
from wmps_acq.tracking.tracker import MOVING_START_CONFIRM

#: The occlusion: 2 s inside a 2.25 s move at 500 mm/s peak (45 deg/s).
OCCLUDED = (0.5, 2.5)
CHI2_6_999 = 22.46
BOUNDS = TrackerSettings()


def _occluded(records: list[Record]) -> list[Record]:
    return [r for r in records if OCCLUDED[0] + 0.04 < r.t < OCCLUDED[1]]


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_flickering_occlusion_holds_the_track_with_honest_covariance(seed: int) -> None:
    hide = flicker(*OCCLUDED, 3, 5, seed)
    run = simulate(scenario(moves(500.0, 1), 2.85), seed=seed, visibility=hide)
    records = track(run)
    occluded = _occluded(records)
    assert len(occluded) >= 55
    assert all(len(np.unique(r.planes.receiver * 4 + r.planes.transmitter * 2 + r.planes.plane))
               <= 5 for r in occluded)
    published = [r for r in occluded if isinstance(r.result.solution, PoseSolution)]
    assert len(published) >= 0.4 * len(occluded)
    for r in published:
        s = r.result.solution
        assert isinstance(s, PoseSolution)
        assert r.result.source == "track"
        assert not r.result.determined
        assert np.max(s.std_position_mm) <= BOUNDS.max_position_std_mm
        assert np.max(s.std_rotation_deg) <= BOUNDS.max_rotation_std_deg
    nees = np.array([r.nees for r in published])
    assert 2.5 <= nees.mean() <= 8.0, nees.mean()
    assert np.mean(nees > CHI2_6_999) <= 0.05
    refused = [r.result.solution for r in occluded if r not in published]
    assert all(isinstance(s, Insufficient) and "exceeds the bound" in s.reason for s in refused)
    after = [r for r in records if r.t > OCCLUDED[1] + 0.1]
    assert after
    assert all(isinstance(r.result.solution, PoseSolution) and r.result.determined for r in after)


def _five(receiver: IntArray, tx: int, plane: int) -> NDArray[np.bool_]:
    """The crossings of five fixed planes: receivers 1 and 4 (two planes each) and 6 (one)."""
    kept = {(0, 1, 1), (0, 2, 2), (3, 1, 2), (3, 2, 1), (5, 1, 1)}
    return np.array([(int(r), tx, plane) in kept for r in receiver], dtype=bool)


def _fixed_five(t: FloatArray, receiver: IntArray, tx: int, plane: int) -> NDArray[np.bool_]:
    """Over the occlusion only the five fixed planes remain."""
    inside = (t >= OCCLUDED[0]) & (t < OCCLUDED[1])
    out: NDArray[np.bool_] = ~inside | _five(receiver, tx, plane)
    return out


def test_a_pose_direction_unobserved_for_long_is_refused_then_recovered() -> None:
    run = simulate(scenario(moves(500.0, 1), 2.85), seed=3, visibility=_fixed_five)
    records = track(run)
    occluded = _occluded(records)
    published = [r for r in occluded if isinstance(r.result.solution, PoseSolution)]
    for r in published:  # whatever is published during the occlusion is honest
        assert r.nees <= CHI2_6_999
    late = [r for r in occluded if r.t > OCCLUDED[0] + 0.5]
    assert all(isinstance(r.result.solution, Insufficient) for r in late)
    assert any("track lost" in r.result.solution.reason for r in occluded
               if isinstance(r.result.solution, Insufficient))
    back = [r for r in records if r.t > OCCLUDED[1]]
    assert all(isinstance(r.result.solution, PoseSolution) for r in back)
    assert back[0].result.restarted
    assert np.mean([r.nees for r in back]) <= 9.0


def test_minimal_six_plane_cycles_update_the_track_without_restarting() -> None:
    """Regression: a 6-plane cycle failed the (n - 6)-dof gate meant for a cycle's own fit
    (none is left), restarted the track, and the restart took the best of several roots,
    publishing a pose 200 mm off."""
    run = simulate(scenario(moves(500.0, 1), 2.85), seed=4, visibility=flicker(0.5, 1.5, 6, 6, 4))
    inside = [r for r in track(run) if 0.54 < r.t < 1.5]
    assert len(inside) >= 25
    assert not any(r.result.restarted for r in inside)
    published = [r for r in inside if r.error is not None]
    assert len(published) >= 0.8 * len(inside)
    assert max(float(np.linalg.norm(r.error[3:])) for r in published if r.error is not None) < 1.0
    assert np.mean([r.nees for r in published]) <= 9.0


@pytest.mark.parametrize("hidden_from", [0.9, 1.2, 1.5])
def test_a_restart_on_a_moving_body_after_a_gap_is_not_a_blurred_static_pose(
    hidden_from: float,
) -> None:
    """Regression: after a gap longer than ``max_gap_s`` in the middle of a move, the
    restart's robust static solver made the blurred crossings of the moving body fit one
    pose by discarding half of them as outliers; the tracker took that for stillness and
    published a static pose ~1-3 mm off with its ~0.03 mm covariance (NEES ~1e4). The
    restart is a moving start: its motion, fitted from one cycle, is published once the
    cycles after it confirm it."""
    hidden_to = hidden_from + 0.55
    run = simulate(scenario(moves(250.0, 1), 2.85), seed=0,
                   visibility=lambda t, *_: (t < hidden_from) | (t >= hidden_to))
    run = replace(run, cycles=[c for c in run.cycles if np.any(c.valid1 | c.valid2)])
    after = [r for r in track(run, robust=True) if r.t >= hidden_to]
    assert after[0].speed_mm_s > 100.0  # the body moves through the restart
    assert after[0].result.restarted
    waiting = after[:MOVING_START_CONFIRM]
    for r in waiting:
        assert isinstance(r.result.solution, Insufficient)
        assert "confirms" in r.result.solution.reason
    first = after[MOVING_START_CONFIRM]
    assert isinstance(first.result.solution, PoseSolution)
    assert first.result.source == "track"
    assert not first.result.still
    assert first.error is not None
    assert first.nees <= CHI2_6_999
    assert float(np.linalg.norm(first.error[3:])) < 0.2


def test_an_unconfirmed_track_under_occlusion_is_bounded_as_any_track() -> None:
    """Regression: a moving start followed at once by the same five planes every cycle kept
    its unconfirmed track for the whole occlusion (25 cycles), each refused only as awaiting
    confirmation, never as beyond the bound, and never dropped. The bound applies first:
    the track is lost as a confirmed one would be, and restarts when the planes return."""
    gap, five = (0.9, 1.45), (1.49, 2.3)

    def hide(t: FloatArray, receiver: IntArray, tx: int, plane: int) -> NDArray[np.bool_]:
        in_gap = (t >= gap[0]) & (t < gap[1])
        in_five = (t >= five[0]) & (t < five[1])
        out: NDArray[np.bool_] = ~in_gap & (~in_five | _five(receiver, tx, plane))
        return out

    run = simulate(scenario(moves(500.0, 1), 2.85), seed=3, visibility=hide)
    run = replace(run, cycles=[c for c in run.cycles if np.any(c.valid1 | c.valid2)])
    after = [r for r in track(run) if r.t >= gap[1]]
    start, occluded = after[0], [r for r in after if five[0] + 0.04 < r.t < five[1]]
    assert start.speed_mm_s > 100.0
    assert start.result.restarted
    assert len(occluded) >= 20
    reasons = [r.result.solution.reason for r in occluded
               if isinstance(r.result.solution, Insufficient)]
    assert len(reasons) == len(occluded)  # nothing published
    assert not any("confirms" in reason for reason in reasons)
    assert any("track lost" in reason for reason in reasons)
    back = [r for r in after if r.t > five[1] + 0.1]
    assert back
    assert all(isinstance(r.result.solution, PoseSolution) for r in back)
    assert np.mean([r.nees for r in back]) <= 9.0
