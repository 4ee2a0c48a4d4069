"""Track (re)starts that must not presume stillness without evidence, and a gate that
must not keep the crossings agreeing with a refuted prediction.

Ground truth is the emulator's trajectory (`tests.tracking_scenes`); a published pose
must be covered by its own covariance (NEES against chi-square(6), each axis within a
few sigma), otherwise the cycle must be refused with a reason.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
from numpy.typing import NDArray

from tests.tracking_scenes import (
    MOVE_DIR,
    START_MM,
    START_OPK_DEG,
    Record,
    Run,
    Visibility,
    moves,
    scenario,
    simulate,
    track,
)
from wmps_acq.geometry import FloatArray, IntArray
from wmps_acq.solvers import Insufficient, PoseSolution
from wmps_acq.tracking.tracker import MOVING_START_PLANES

#: chi-square(6) at 1 - 1e-4: a pose beyond it is not covered by its covariance.
CHI2_6 = 27.9
#: Four receivers, each seen by one transmitter: 8 distinct planes (< MOVING_START_PLANES).
FOUR_BY_ONE = {(0, 1), (1, 2), (2, 1), (3, 2)}
UNCONFIRMED = "a moving start: its motion awaits a cycle that confirms it"


def _four_by_one(from_s: float) -> Visibility:
    """Everything before ``from_s``, FOUR_BY_ONE from then on."""

    def keep(t: FloatArray, receiver: IntArray, tx: int, plane: int) -> NDArray[np.bool_]:
        pairs = np.array([(int(r), tx) in FOUR_BY_ONE for r in receiver], dtype=bool)
        out: NDArray[np.bool_] = (t < from_s) | pairs
        return out

    return keep


def _hidden(run: Run, t0: float, t1: float) -> Run:
    """The run without the cycles that start in [t0, t1): every receiver hidden."""
    return replace(run, cycles=[c for c in run.cycles if not t0 <= c.t_sync_s.min() < t1])


def _z(r: Record) -> float:
    """Worst axis of the published pose's error in its own sigmas."""
    s = r.result.solution
    assert isinstance(s, PoseSolution)
    assert r.error is not None
    return float(np.max(np.abs(r.error) / np.sqrt(np.diag(s.covariance))))


def test_a_restart_on_a_moving_body_from_too_few_planes_publishes_no_still_pose() -> None:
    """The body moves at ~230 mm/s; all receivers hidden for 0.6 s (> max_gap: the track
    restarts), then four receivers seen by one transmitter each. The restart's cycle
    cannot show motion (8 planes, pose and rate are 12 unknowns), so it must not be taken
    for a still one: before, its static fit was published as still, 2.8 mm / 1.5 deg off
    at a stated 0.07 mm / 0.03 deg (NEES ~12000) with zero velocity."""
    run = simulate(scenario(moves(250.0, 1), 1.8), seed=1, visibility=_four_by_one(1.2))
    records = track(_hidden(run, 0.6, 1.2), robust=True)
    after = [r for r in records if r.t >= 1.2]
    assert after[0].speed_mm_s > 200.0
    assert after[0].result.restarted
    assert len(np.unique(after[0].planes.receiver)) == 4
    published = [r for r in after if isinstance(r.result.solution, PoseSolution)]
    for r in published:
        assert r.nees < CHI2_6, (r.t, r.nees)
        assert _z(r) < 4.0
        assert not r.result.still
        assert r.result.source == "track"
        velocity = r.result.velocity_mm_s
        assert velocity is not None
        assert np.linalg.norm(velocity) > 150.0  # the body's motion, not zero
    assert isinstance(after[0].result.solution, Insufficient)
    assert after[0].result.solution.reason == UNCONFIRMED
    assert len(published) >= len(after) - 3  # the start and its confirmations, no more


def test_a_still_body_seen_by_too_few_planes_gets_its_static_pose_after_two_cycles() -> None:
    """The other side of the rule: a still body on 8 planes from the first cycle. The start
    cannot show stillness, so the next cycles do (a stillness window opened with the static
    pose): from the second confirming cycle on, every cycle is the static solver's pose,
    honest, with zero motion."""
    run = simulate(scenario(moves(0.0), 0.6), seed=2, visibility=_four_by_one(0.0))
    records = track(run, robust=True)
    assert all(len(np.unique(r.planes.receiver)) == 4 for r in records)
    assert MOVING_START_PLANES > 8
    first, second, *rest = records
    for r in (first, second):
        assert isinstance(r.result.solution, Insufficient)
        assert r.result.solution.reason == UNCONFIRMED
    assert len(rest) >= 10
    for r in rest:
        assert r.result.still
        assert r.result.source == "cycle"
        assert r.nees < CHI2_6, (r.t, r.nees)


def _short_move(distance_mm: float, move_s: float) -> dict[str, object]:
    """Still for 1 s, a minimum-jerk move along MOVE_DIR, still again (no rotation)."""
    start, end = START_MM.tolist(), (START_MM + distance_mm * MOVE_DIR).tolist()
    opk = START_OPK_DEG.tolist()
    return {"type": "waypoints", "max_speed_mm_s": 5000.0, "max_accel_mm_s2": 1e6,
            "max_rate_deg_s": 2000.0, "max_angular_accel_deg_s2": 1e6, "waypoints": [
                {"position_mm": start, "omega_phi_kappa_deg": opk, "dwell_s": 1.0},
                {"position_mm": end, "omega_phi_kappa_deg": opk, "dwell_s": 0.5,
                 "move_s": move_s},
            ]}  # fmt: skip


def test_a_prediction_refuted_at_a_hard_stop_restarts_the_track() -> None:
    """100 mm in 0.2 s (peak 940 mm/s, 1.5 g; no reflections in the scene). At the stop
    the prediction still moves: half the clean crossings failed the gate even at the
    largest process-noise scale and the track went on with the half that agreed with it
    (12 of 24, two cycles running), publishing the body at rest 2.4 and 6.0 mm off at a
    stated 0.29 and 0.49 mm (NEES 87, 76). A prediction that no noise scale reconciles
    is refuted: the track restarts, and the restart, within a track that knew the body
    to be moving, does not presume stillness from one cycle."""
    run = simulate(scenario(_short_move(100.0, 0.2), 1.6), seed=0)
    assert not any(c.outlier.any() for c in run.cycles)
    records = track(run, robust=True)
    published = [r for r in records if isinstance(r.result.solution, PoseSolution)]
    assert len(published) >= 0.8 * len(records)  # the moving starts wait, the rest is there
    for r in published:
        assert r.nees < 2.0 * CHI2_6, (r.t, r.nees)
        assert _z(r) < 6.0, (r.t, _z(r))
    for r in published:  # no reflections here: a pose sets no crossing aside
        assert r.result.gated_rows.size <= max(1.0, 0.1 * len(r.planes)), r.t
    stop = [r for r in records if 1.2 <= r.t < 1.25]
    assert stop
    assert all(r.speed_mm_s < 1.0 for r in stop)
    # the refuted prediction restarted the track as the body came to rest, and that
    # restart (within a track that knew the body to be moving) presumed no stillness
    restarts = [r for r in records if 1.1 <= r.t < 1.25 and r.result.restarted]
    assert restarts
    assert not any(r.result.still for r in restarts)
