"""A transmitter knocked out of place since its calibration, a still target, tracking on
(the default): the fit diagnostics must say so, and the refused cycles must stay cheap.

The moved transmitter biases every static fit alike; the tracker's start fits the misfit
as motion, the next cycle refutes it, and so on every cycle. The variance factor, fed
from still cycles only, stayed empty from a 5 mm move on (no warning, while tracking off
warned of 10), every cycle's reason blamed motion, and each restart's static solve
searched every root: 20-100 ms a cycle against 34 ms cycles. Truth: the simulator's
transmitter where it stands, the configuration's moved along x.
"""

from __future__ import annotations

import time
from dataclasses import replace

import numpy as np
import pytest

from tests.test_tracking_engine import _engine
from tests.tracking_scenes import Run, moves, scenario, simulate
from wmps_acq.config.models import TrackingConfig
from wmps_acq.engine.pose_engine import PoseEngine
from wmps_acq.geometry import PlaneSet, TransmitterArray
from wmps_acq.service.health import VARIANCE_FACTOR_WARN, FitWarnings
from wmps_acq.solvers import Insufficient, PoseSolution, solve_pose
from wmps_acq.tracking import Tracker, TrackerSettings


@pytest.fixture(scope="module")
def still() -> Run:
    return simulate(scenario(moves(0.0), 3.0), seed=6)


def _moved(run: Run, dx_mm: float) -> Run:
    """The run with transmitter 1 configured ``dx_mm`` along -x from where it stands."""
    txs = list(run.array.transmitters)
    txs[0] = replace(txs[0], T_tx2glob_mm=txs[0].T_tx2glob_mm - np.array([dx_mm, 0.0, 0.0]))
    return replace(run, array=TransmitterArray(txs))


def _solve_all(run: Run, engine: PoseEngine) -> list[float]:
    """Every cycle through the engine; each one's solve thread time (s)."""
    times = []
    for k, cycle in enumerate(run.cycles):
        t0 = time.thread_time()
        engine.solve_object("target", k, cycle)
        times.append(time.thread_time() - t0)
    return times


def test_a_moved_transmitter_shows_in_the_variance_factor_with_tracking_on(still: Run) -> None:
    """5 mm: no pose fits, the static fits do not move; the factor with tracking on is
    what tracking off reports (it was empty: no warning), and the reason names the
    calibration instead of a moving start."""
    run = _moved(still, 5.0)
    untracked = _engine(run, tracking=None)
    _solve_all(run, untracked)
    reference = untracked.stats.variance_factor["target"]
    assert reference > 2.0 * VARIANCE_FACTOR_WARN
    tracked = _engine(run, tracking=TrackingConfig())
    _solve_all(run, tracked)
    stats = tracked.stats
    assert stats.variance_factor["target"] == pytest.approx(reference, rel=0.25)
    assert [w for w in FitWarnings().check(stats) if w.startswith("object target: ")]
    assert sorted(stats.transmitter_rows) == [1, 2]
    reason = stats.last_insufficient["target"]
    assert "calibration" in reason, reason
    assert not reason.startswith("all_planes_motion: a moving start"), reason


def test_the_true_calibration_still_gives_one(still: Run) -> None:
    """No false alarm: the honest model's factor and misfits stay near 1, every cycle
    published, none of it from withheld start fits."""
    engine = _engine(still, tracking=TrackingConfig())
    _solve_all(still, engine)
    assert engine.stats.solved == {"target": len(still.cycles)}
    assert engine.stats.variance_factor["target"] == pytest.approx(1.0, abs=0.15)


def test_a_restart_gives_the_static_solver_the_tracks_last_pose(still: Run) -> None:
    """Every restart within a track starts the static solve from the track's newest pose
    (the refuted one's, a cycle old), not from nothing: the search of every root that a
    misfitting calibration made each cycle pay (old code: the prior was None at every
    start)."""
    run = _moved(still, 5.0)
    p = run.receivers_obj_mm
    tracker = Tracker(p, TrackerSettings())
    priors: list[PoseSolution | None] = []

    def static_solve(planes: PlaneSet, prior: PoseSolution | None) -> PoseSolution | Insufficient:
        priors.append(prior)
        return solve_pose(planes, p, prior=prior, robust=True)

    restarts = 0
    for cycle in run.cycles:
        before = len(priors)
        had_track = tracker.state is not None
        result = tracker.step(run.planes(cycle), static_solve)
        if result.restarted and had_track:
            restarts += 1
            assert len(priors) > before
            start = priors[-1]  # the restart's static solve is the step's last
            assert start is not None  # and it had a start value
            _, T = run.pose_at(float(np.mean(run.planes(cycle).time_s)))
            assert np.linalg.norm(start.T_obj2glob_mm - T) < 20.0  # the body, 5 mm biased
    assert restarts > 0.5 * len(run.cycles)


@pytest.mark.parametrize("dx_mm", [5.0, 10.0])
def test_a_refused_cycle_stays_cheap(still: Run, dx_mm: float) -> None:
    """Every cycle refused (5 mm: the starts' motion refuted; 10 mm: the static solver
    refuses too): a cycle's median solve thread time was 15 and 23 ms here (41 ms on the
    service's scene, where a 34 ms cycle period let the live solver's backlog grow), now
    1.4 and 1.9 ms (the bound leaves room for a loaded host)."""
    run = _moved(still, dx_mm)
    engine = _engine(run, tracking=TrackingConfig())
    times = _solve_all(run, engine)
    assert engine.stats.solved.get("target", 0) <= 2
    assert float(np.median(times)) < 0.006, np.median(times)
