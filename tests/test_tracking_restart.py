"""A gate that must not keep the crossings agreeing with a refuted prediction, and the
restart that follows it.

Ground truth is the emulator's trajectory (`tests.tracking_scenes`); a published pose
must be covered by its own covariance (NEES against chi-square(6), each axis within a
few sigma), otherwise the cycle must be refused with a reason.
"""

from __future__ import annotations

import numpy as np

from tests.tracking_scenes import (
    MOVE_DIR,
    START_MM,
    START_OPK_DEG,
    Record,
    scenario,
    simulate,
    track,
)
from wmps_acq.solvers import PoseSolution

#: chi-square(6) at 1 - 1e-4: a pose beyond it is not covered by its covariance.
CHI2_6 = 27.9


def _z(r: Record) -> float:
    """Worst axis of the published pose's error in its own sigmas."""
    s = r.result.solution
    assert isinstance(s, PoseSolution)
    assert r.error is not None
    return float(np.max(np.abs(r.error) / np.sqrt(np.diag(s.covariance))))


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
