"""``[[points]]`` receivers (probes) that move: located with their crossings moved to one
instant by the point's track (`wmps_acq.tracking.point_track`), published within their
stated uncertainty of the truth or not at all.

Before, every cycle was located as if the receiver were still: a probe at 30 mm/s was
published up to 0.74 mm off at a stated 1-sigma of 0.05 mm (45 % of its points beyond
4 sigma), at 1 m/s 23 mm off. Truth is the emulator's trajectory (`tests.tracking_scenes`:
exact crossing times of the moving receiver, the seed paper's transmitters, 2 arcsec).
"""

from __future__ import annotations

import tomllib
from dataclasses import replace

import numpy as np
import pytest
from scipy.stats import chi2

from drivers.base import Arrival
from simulator.emulator import Emulator
from simulator.scenario import Scenario
from simulator.service_config import service_config_toml
from tests.tracking_scenes import SCENARIO_PATH, Run, moves, simulate
from wmps_acq.config import ServiceConfig
from wmps_acq.config.models import TrackingConfig
from wmps_acq.engine.cycle_planes import planes_from_cycle
from wmps_acq.engine.pose_engine import CycleResult, PoseEngine
from wmps_acq.protocol import Heartbeat, Hello, Sweep
from wmps_acq.protocol.decode import decode_frame
from wmps_acq.service.pipeline import Pipeline
from wmps_acq.solvers import Insufficient, PointSolution, locate_point
from wmps_acq.tracking import TrackerSettings
from wmps_acq.tracking.point_track import START_REASON, process_noise, transition
from wmps_acq.tracking.state import MotionState, predict

#: The probe: one receiver of the seed target, 200 mm from its origin.
PROBE = [{"processor": 1, "channel": 9, "position_mm": [0.0, 200.0, 0.0]}]
#: chi2(3) quantiles: a published point's NEES beyond the far one is a wrong point.
NEES_999 = float(chi2.isf(1e-3, 3))  # 16.3
NEES_FAR = float(chi2.isf(1e-6, 3))  # 30.7
JITTER = 2e-6


def _probe_data(peak_mm_s: float, duration_s: float = 2.85, **noise: float) -> dict[str, object]:
    data = tomllib.loads(SCENARIO_PATH.read_text(encoding="utf-8"))
    obj = data["objects"][0]
    obj["name"] = "probe"
    obj["receivers"] = PROBE
    obj["motion"] = moves(peak_mm_s, 1)
    data["obstacles"] = []
    data["duration_s"] = duration_s
    data["noise"].update(noise)
    return data


def _probe_run(peak_mm_s: float, seed: int, **noise: float) -> Run:
    return simulate(Scenario.from_dict(_probe_data(peak_mm_s, **noise)), seed=seed)


def _engine(run: Run, tracking: TrackingConfig | None = None) -> PoseEngine:
    return PoseEngine(
        run.array, [], sigma_theta_rad=run.sigma_theta_rad, period_jitter=JITTER,
        tracking=TrackingConfig() if tracking is None else tracking,
    )


def _truth(run: Run, t: float) -> np.ndarray:
    R, T = run.pose_at(t)
    out: np.ndarray = R @ run.receivers_obj_mm[0] + T
    return out


def _nees(run: Run, s: PointSolution) -> float:
    e = s.position_mm - _truth(run, s.t_s)
    return float(e @ np.linalg.solve(s.covariance_mm2, e))


def _located(run: Run, engine: PoseEngine) -> list[CycleResult]:
    return [engine.locate("probe", k, c) for k, c in enumerate(run.cycles)]


@pytest.mark.parametrize(("peak", "seed"), [(100.0, 3), (1000.0, 4)])
def test_a_moving_probe_is_published_within_its_stated_uncertainty(
    peak: float, seed: int
) -> None:
    run = _probe_run(peak, seed)
    engine = _engine(run)
    results = _located(run, engine)
    published = [r.solution for r in results if isinstance(r.solution, PointSolution)]
    nees = np.array([_nees(run, s) for s in published])
    assert nees.max() <= NEES_FAR, nees.max()  # before: 1e3-1e5 at speed
    assert np.mean(nees > NEES_999) <= 0.02
    assert 1.5 <= nees.mean() <= 4.5  # 3 is honest
    moving = [s for s in published if run.speed_at(s.t_s) > 0.5 * peak]
    assert len(moving) >= 30  # the move is covered, not refused
    assert len(published) >= 0.9 * len(run.cycles)
    # the published motion is the point's
    for r in results:
        s = r.solution
        if isinstance(s, PointSolution) and run.speed_at(s.t_s) > 0.5 * peak:
            v_true = (_truth(run, s.t_s + 1e-4) - _truth(run, s.t_s - 1e-4)) / 2e-4
            assert r.velocity_mm_s is not None
            assert np.linalg.norm(r.velocity_mm_s - v_true) < 0.05 * peak


def test_a_probe_seen_first_while_moving_publishes_nothing_until_its_motion_is_known() -> None:
    run = _probe_run(1000.0, 5)
    engine = _engine(run)
    mid = 40  # the service starts in the middle of the move (~900 mm/s)
    first = engine.locate("probe", 0, run.cycles[mid])
    assert run.speed_at(float(np.mean(run.cycles[mid].t_sync_s))) > 800.0
    assert isinstance(first.solution, Insufficient)
    assert first.solution.reason == START_REASON
    assert engine.stats.insufficient["probe"] == 1
    assert engine.stats.last_insufficient["probe"] == f"locate: {START_REASON}"
    assert engine.stats.track_restarts["probe"] == 1
    # the static fix of that cycle is what used to be published: far off its stated sigma
    planes = planes_from_cycle(run.cycles[mid], run.array, run.sigma_theta_rad, JITTER)[0]
    static = locate_point(planes)
    if isinstance(static, PointSolution):
        assert _nees(run, static) > NEES_FAR
    later = [engine.locate("probe", k, c) for k, c in enumerate(run.cycles[mid + 1 : mid + 12])]
    located = [r.solution for r in later if isinstance(r.solution, PointSolution)]
    assert len(located) >= 7  # a few cycles to learn the motion
    assert all(_nees(run, s) <= NEES_FAR for s in located)


def test_a_still_probe_publishes_its_static_fix() -> None:
    """What the service published before for a still probe, it still does (once its
    stillness is known), bit for bit; the start costs a few cycles."""
    run = _probe_run(0.0, 6)
    engine = _engine(run)
    settings = TrackerSettings()
    exact = 0
    for k, cycle in enumerate(run.cycles):
        result = engine.locate("probe", k, cycle)
        planes = planes_from_cycle(cycle, run.array, run.sigma_theta_rad, JITTER)[0]
        static = locate_point(planes)
        s = result.solution
        if k >= settings.still_cycles and isinstance(static, PointSolution):
            assert isinstance(s, PointSolution)
            assert np.array_equal(s.position_mm, static.position_mm)
            assert np.array_equal(s.covariance_mm2, static.covariance_mm2)
            assert s.t_s == static.t_s
            exact += 1
    assert exact >= len(run.cycles) - settings.still_cycles - 1
    # what the start costs: the cycles before the track knows the point's motion
    assert engine.stats.insufficient.get("probe", 0) <= 4


def test_a_still_probe_is_counted_still_with_zero_velocity() -> None:
    run = _probe_run(0.0, 6)
    engine = _engine(run)
    results = _located(run, engine)
    still = results[TrackerSettings().still_cycles :]
    assert all(r.velocity_mm_s is not None and not np.any(r.velocity_mm_s) for r in still)
    assert engine.stats.still_cycles["probe"] >= len(still) - 1


def test_reflections_on_a_moving_probe_are_gated_against_its_track() -> None:
    """With 4 planes a cycle's own chi2 can tell that a crossing is wrong but not which;
    the track's prediction can: the gated point is located from the others."""
    run = _probe_run(500.0, 7, outlier_probability=0.06, outlier_min_deg=0.2,
                     outlier_max_deg=3.0)
    engine = _engine(run)
    reflected = caught = 0
    nees = []
    for k, cycle in enumerate(run.cycles):
        result = engine.locate("probe", k, cycle)
        s = result.solution
        truth = Run.outliers(cycle)
        reflected += int(np.count_nonzero(truth))
        if isinstance(s, PointSolution):
            nees.append(_nees(run, s))
            assert not np.any(truth[s.plane_rows]), k  # no reflection in a published point
            caught += int(np.count_nonzero(truth))
    assert reflected >= 10  # the test has reflections to catch
    assert caught >= 0.5 * reflected  # most reflected cycles still give a point
    assert engine.stats.gated_planes["probe"] >= 0.5 * reflected
    assert len(nees) >= 0.85 * len(run.cycles)
    assert max(nees) <= NEES_FAR
    assert np.mean(nees) <= 4.5


def test_without_tracking_points_are_located_as_still() -> None:
    run = _probe_run(100.0, 8)
    engine = _engine(run, TrackingConfig(enabled=False))
    for k, cycle in enumerate(run.cycles[:20]):
        s = engine.locate("probe", k, cycle).solution
        planes = planes_from_cycle(cycle, run.array, run.sigma_theta_rad, JITTER)[0]
        static = locate_point(planes)
        assert type(s) is type(static)
        if isinstance(s, PointSolution):
            assert isinstance(static, PointSolution)
            assert np.array_equal(s.position_mm, static.position_mm)


def test_moving_probe_payloads_are_within_their_std_mm() -> None:
    """The full service path (emulator frames -> assembler -> engine -> point payloads),
    judged on the payload's own fields against the emulator's truth."""
    data = _probe_data(100.0)
    sc = Scenario.from_dict(data)
    emulator = Emulator(sc, seed=11)
    text = service_config_toml(
        sc, [{"kind": "udp", "bind": "127.0.0.1:9"}], {"host": "127.0.0.1", "port": 1883}
    )
    pipeline = Pipeline(
        ServiceConfig.model_validate(tomllib.loads(text)), "run", live_host_times=False
    )
    points = []
    for host_s, frames in emulator.events(seconds=sc.duration_s):
        msgs = [m for m in map(decode_frame, frames) if isinstance(m, Sweep | Heartbeat | Hello)]
        points += pipeline.solve(pipeline.ingest(Arrival(host_s, "emulator", frames, msgs))).points
    points += pipeline.solve(pipeline.flush()).points
    assert len(points) >= 70  # of 81 cycles
    z = []
    for p in points:
        t = emulator.truth.clock(1).true_time(p.t)
        truth = emulator.truth.receivers_glob_mm("probe", t)[0]
        z.append(np.abs(np.array(p.position_mm) - truth) / np.array(p.std_mm))
    z_arr = np.array(z)
    assert z_arr.max() <= 4.5, z_arr.max()  # before: 42 sigma, 66 % of points beyond 4
    assert np.mean(z_arr > 3.0) <= 0.02


def test_the_point_motion_model_is_the_objects_trackers() -> None:
    """The point's constant-jerk model (transition, white-snap process noise) is the
    position part of the objects' tracker's (`tracking.state`)."""
    s = TrackerSettings()
    order, dt = s.order, 0.031
    lin = np.concatenate([np.arange(6 * k + 3, 6 * k + 6) for k in range(order + 1)])
    rng = np.random.default_rng(1)
    deriv = rng.normal(size=(order, 6)) * 100.0
    cov = np.eye(6 * (order + 1))
    state = MotionState(0.0, np.eye(3), np.zeros(3), deriv, cov)
    pred = predict(state, dt, s.psd_mm, s.psd_rad)
    z = np.concatenate([np.zeros(3), deriv[:, 3:].ravel()])
    F = transition(dt, order)
    assert np.allclose(F @ z, np.concatenate([pred.x_mm, pred.deriv[:, 3:].ravel()]))
    Q = process_noise(dt, order, s.psd_mm)
    assert np.allclose(F @ F.T + Q, pred.cov[np.ix_(lin, lin)], rtol=1e-9, atol=1e-9)


def test_a_lost_probe_restarts_after_a_gap() -> None:
    run = _probe_run(1000.0, 9)
    engine = _engine(run)
    cycles = run.cycles[:30] + run.cycles[50:]  # unseen for ~0.65 s, mid-move
    results = [engine.locate("probe", k, c) for k, c in enumerate(cycles)]
    assert isinstance(results[30].solution, Insufficient)
    assert results[30].solution.reason == START_REASON
    assert engine.stats.track_restarts["probe"] == 2
    located = [r.solution for r in results if isinstance(r.solution, PointSolution)]
    assert all(_nees(run, s) <= NEES_FAR for s in located)


def test_non_finite_planes_never_reach_the_track() -> None:
    run = _probe_run(100.0, 10)
    engine = _engine(run)
    for k, cycle in enumerate(run.cycles[:15]):
        engine.locate("probe", k, cycle)
    bad = replace(run.cycles[15], dt1_s=np.full(len(run.cycles[15].dt1_s), np.nan))
    assert isinstance(engine.locate("probe", 15, bad).solution, Insufficient)
    after = [engine.locate("probe", k, c) for k, c in enumerate(run.cycles[16:30], 16)]
    located = [r.solution for r in after if isinstance(r.solution, PointSolution)]
    assert located
    assert all(np.all(np.isfinite(s.position_mm)) for s in located)
