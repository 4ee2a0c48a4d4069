"""The variance factor of an object's static fits: 1 when the model fits the data, and
the warning when a systematic error (angles scaled, as a drifted calibration scales them)
makes every fit's chi2 a little too large, which no single fit's consistency test shows."""

from __future__ import annotations

from dataclasses import replace

import pytest

from tests.test_tracking_engine import _engine, _results
from tests.tracking_scenes import Run, moves, scenario, simulate
from wmps_acq.config.models import TrackingConfig
from wmps_acq.engine.pose_engine import EngineStats
from wmps_acq.service.health import VARIANCE_FACTOR_WARN, VarianceFactorCheck
from wmps_acq.service.solving import merge_stats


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


def test_a_tracked_moving_target_gives_one() -> None:
    """Two moves with dwells, tracked: the factor, from the still cycles' static fits (a
    track pose's chi2 has a prior and is left out), is 1: no false warning."""
    run = simulate(scenario(moves(500.0, 2), 6.0), seed=4)
    engine = _engine(run, tracking=TrackingConfig())
    _results(run, engine)
    assert engine.stats.track_poses["target"] > 50
    assert engine.stats.variance_factor["target"] == pytest.approx(1.0, abs=0.2)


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
