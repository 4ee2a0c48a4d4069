"""The variance factor of an object's static fits: 1 when the model fits the data, and
the warning when a systematic error (angles scaled, as a drifted calibration scales them)
makes every fit's chi2 a little too large, which no single fit's consistency test shows;
and each transmitter's share of the misfit, which points at a transmitter that moved."""

from __future__ import annotations

import tomllib
from dataclasses import replace

import numpy as np
import pytest

from simulator.emulator import Emulator
from simulator.scenario import Scenario
from simulator.service_config import service_config_toml
from tests.service_harness import SCENARIOS, offline_pipeline
from tests.test_tracking_engine import _engine, _results
from tests.tracking_scenes import Run, moves, scenario, simulate
from wmps_acq.config.models import ServiceConfig, TrackingConfig
from wmps_acq.engine.pose_engine import EngineStats
from wmps_acq.engine.variance_factor import (
    TransmitterMisfit,
    VarianceFactor,
    transmitter_factors,
)
from wmps_acq.service.health import (
    VARIANCE_FACTOR_WARN,
    FitWarnings,
    TransmitterMisfitCheck,
    VarianceFactorCheck,
    compose_health,
)
from wmps_acq.service.solving import merge_stats
from wmps_acq.solvers import PoseSolution, solve_pose
from wmps_acq.solvers.result import make_pose


def _scaled(run: Run, ppm: float) -> Run:
    k = 1.0 + ppm * 1e-6
    return replace(run, cycles=[replace(c, dt1_s=c.dt1_s * k, dt2_s=c.dt2_s * k)
                                for c in run.cycles])  # fmt: skip


@pytest.fixture(scope="module")
def still() -> Run:
    return simulate(scenario(moves(0.0), 3.0), seed=6)


@pytest.mark.parametrize("tracking", [None, TrackingConfig()])
def test_an_honest_model_gives_one_and_a_scaled_angle_more(
    still: Run, tracking: TrackingConfig | None
) -> None:
    honest = _engine(still, tracking=tracking)
    _results(still, honest, 5)
    assert honest.stats.variance_factor == {}  # 5 fits of 18 dof: too few to say
    _results(still, honest)
    assert honest.stats.variance_factor["target"] == pytest.approx(1.0, abs=0.15)
    biased = _engine(_scaled(still, 10.0), tracking=tracking)
    results = _results(_scaled(still, 10.0), biased)
    assert biased.stats.solved == {"target": len(results)}  # every fit passed its own test
    assert biased.stats.variance_factor["target"] > 2.0 * VARIANCE_FACTOR_WARN


@pytest.mark.parametrize("method", ["conventional", "six_point"])
def test_a_paper_methods_poses_are_not_fits_to_diagnose(still: Run, method: str) -> None:
    """Their residuals are not a least-squares fit's (no chi2): both diagnostics leave
    them out, so a forced paper method reports neither (the transmitters' split took
    them, at 1.06-1.09 on this honest scene)."""
    engine = _engine(still, tracking=None, method=method)
    _results(still, engine)
    assert engine.stats.methods == {method: len(still.cycles)}
    assert engine.stats.variance_factor == {}
    assert engine.stats.transmitter_rows == {}


def test_a_tracked_moving_target_gives_one() -> None:
    """Two moves with dwells, tracked: the factor, from the still cycles' static fits (a
    track pose's chi2 has a prior and is left out), is 1: no false warning."""
    run = simulate(scenario(moves(500.0, 2), 6.0), seed=4)
    engine = _engine(run, tracking=TrackingConfig())
    _results(run, engine)
    assert engine.stats.track_poses["target"] > 50
    assert engine.stats.variance_factor["target"] == pytest.approx(1.0, abs=0.2)


def _fit(n_planes: int, chi2: float) -> PoseSolution:
    """A static fit with only what the factor reads: its plane count and chi2."""
    return make_pose("all_planes", np.eye(3), np.zeros(3), np.eye(6), np.zeros(n_planes), (0,),
                     np.arange(n_planes), 0.0, chi2=chi2)  # fmt: skip


def test_the_factor_is_a_mean_over_about_the_last_hundred_fits() -> None:
    """Each fit weighs 1/100, the ones before it 0.99 times what they weighed. By hand:
    fits of 18 dof sum to 1800 (1 - 0.99^n) dof, the 200 the factor needs after n = 12
    (11.7); 300 fits at chi2/dof 1, then 100 at 2, weigh w_old = 0.99^100 (1 - 0.99^300)
    and w_new = 1 - 0.99^100: the factor is (w_old + 2 w_new) / (w_old + w_new). A fit
    with no redundancy (6 planes) changes nothing."""
    factor = VarianceFactor()
    reported = [factor.add(_fit(24, 18.0)) for _ in range(12)]
    assert reported[:11] == [None] * 11
    assert reported[11] == pytest.approx(1.0, rel=1e-12)
    for _ in range(300 - 12):
        factor.add(_fit(24, 18.0))
    for _ in range(100):
        last = factor.add(_fit(24, 36.0))
    w_old, w_new = 0.99**100 * (1.0 - 0.99**300), 1.0 - 0.99**100
    assert last == pytest.approx((w_old + 2.0 * w_new) / (w_old + w_new), rel=1e-9)
    assert factor.dof == pytest.approx(1800.0 * (1.0 - 0.99**400), rel=1e-9)
    before = (factor.chi2, factor.dof)
    assert factor.add(_fit(6, 0.0)) == last
    assert (factor.chi2, factor.dof) == before


def test_the_check_warns_once_per_object_beyond_the_threshold() -> None:
    check = VarianceFactorCheck()
    assert check.check({"a": 1.1, "b": VARIANCE_FACTOR_WARN}) == []
    [warning] = check.check({"a": 1.1, "b": 4.49})
    assert warning.startswith("object b: its static fits' variance factor is 4.5 (1 expected)")
    assert "calibration" in warning
    assert check.check({"a": 1.1, "b": 5.0}) == []  # said once


def test_merged_stats_keep_the_newer_factor() -> None:
    ended = EngineStats(variance_factor={"a": 4.0, "b": 1.0})
    current = EngineStats(variance_factor={"a": 1.1})  # a's solver was replaced
    assert merge_stats([ended, current]).variance_factor == {"a": 1.1, "b": 1.0}


def test_each_transmitters_squares_add_up_to_the_fits_chi2(still: Run) -> None:
    """Independent rows (no shared revolution noise here): the per-transmitter squared
    normalised residuals, unscaled, are the fit's chi2 split by transmitter."""
    planes = still.planes(still.cycles[3])
    assert planes.jitter is None
    fit = solve_pose(planes, still.receivers_obj_mm)
    assert isinstance(fit, PoseSolution)
    misfit = TransmitterMisfit()
    misfit.add(planes, still.receivers_obj_mm, fit)
    n = fit.plane_rows.size
    assert sorted(misfit.rows) == sorted(set(planes.transmitter.tolist()))
    assert sum(misfit.rows.values()) == n
    assert sum(misfit.squares.values()) * (n - 6) / n == pytest.approx(fit.chi2, rel=1e-9)


def test_transmitter_factors_of_an_honest_model_are_one(still: Run) -> None:
    engine = _engine(still, tracking=TrackingConfig())
    _results(still, engine)
    stats = engine.stats
    factors = transmitter_factors(stats.transmitter_squares, stats.transmitter_rows)
    assert sorted(factors) == [1, 2]
    assert all(f == pytest.approx(1.0, abs=0.15) for f in factors.values()), factors


def test_the_odd_transmitter_out_is_warned_of_once() -> None:
    check = TransmitterMisfitCheck()
    assert check.check({1: 7.4, 2: 2.5}) == []  # two: a moved one shares its error
    assert check.check({1: 7.4, 2: 0.0, 3: 0.0}) == []  # no scale to compare with
    assert check.check({1: 1.4, 2: 0.6, 3: 0.5, 4: 0.6}) == []  # odd, but fits
    [warning] = check.check({1: 7.4, 2: 2.5, 3: 1.7, 4: 1.1})
    assert warning.startswith("transmitter 1: its crossings fit the poses 3.5x worse than")
    assert check.check({1: 9.0, 2: 2.5, 3: 1.7, 4: 1.1}) == []  # said once


def test_a_transmitter_moved_in_the_calibration_is_named() -> None:
    """The four-transmitter cell, transmitter 1 moved 1 mm along x in the configuration
    only: its rows fit ~4x worse than the others' median, and it alone is warned of (with
    the true calibration: no warning, every factor near 1)."""
    cell = Scenario.load(SCENARIOS / "cell-occlusion.toml")
    datagrams = list(Emulator(cell).datagrams(3.0))
    config = tomllib.loads(service_config_toml(cell, [{"kind": "udp", "bind": "127.0.0.1:0"}]))
    found = {}
    for moved_mm in (0.0, 1.0):
        config["transmitters"][0]["translation_mm"][0] += moved_mm
        pipeline, cycles, _ = offline_pipeline(ServiceConfig.model_validate(config), datagrams)
        pipeline.solve(cycles)
        stats = pipeline.engine.stats
        found[moved_mm] = transmitter_factors(stats.transmitter_squares, stats.transmitter_rows)
        warnings = [w for w in FitWarnings().check(stats) if w.startswith("transmitter")]
        assert len(warnings) == int(moved_mm > 0), warnings
    assert sorted(found[0.0]) == [1, 2, 3, 4]
    assert all(0.8 < f < 1.2 for f in found[0.0].values()), found
    assert found[1.0][1] > 3.0 * max(f for tx, f in found[1.0].items() if tx != 1), found
    assert warnings[0].startswith("transmitter 1: ")
    health = compose_health(
        run_id="r", uptime_s=1.0, transports=[], assembler=pipeline.assembler.stats,
        engine=stats, publisher=None, queue_drops={}, stage_errors={},
    )  # fmt: skip
    assert health.engine["transmitter_misfit"] == {str(tx): f for tx, f in found[1.0].items()}
    assert "transmitter_squares" not in health.engine
