"""The tracker inside the service: PoseEngine (per object) and the pose payloads.

The engine's public API is unchanged; ``tracking=`` (the ``[tracking]``
section) switches the tracker on for the ``auto`` / ``all_planes`` strategies.
Payloads then carry ``source``, ``velocity_mm_s``, ``angular_rate_deg_s`` and
``t``, the instant the pose describes.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from numpy.typing import NDArray

from tests.tracking_scenes import Run, flicker, moves, pose_error, scenario, simulate
from wmps_acq.config.models import TrackingConfig
from wmps_acq.engine.pose_engine import CycleResult, ObjectModel, PoseEngine
from wmps_acq.geometry import FloatArray, IntArray
from wmps_acq.service.payload_builder import PayloadBuilder
from wmps_acq.solvers import Insufficient, PoseSolution

IDS = tuple(f"1:{c}" for c in range(1, 7))


def _engine(
    run: Run,
    *,
    tracking: TrackingConfig | None,
    method: str = "auto",
) -> PoseEngine:
    target = ObjectModel("target", run.receivers_obj_mm, IDS)
    return PoseEngine(
        run.array, [target], method=method, sigma_theta_rad=run.sigma_theta_rad,
        tracking=tracking,
    )


def _results(run: Run, engine: PoseEngine, n: int | None = None) -> list[CycleResult]:
    return [engine.solve_object("target", k, c) for k, c in enumerate(run.cycles[:n])]


@pytest.fixture(scope="module")
def moving() -> Run:
    return simulate(scenario(moves(1000.0, 1), 2.85), seed=8)


def test_tracked_payloads_carry_source_motion_and_their_instant(moving: Run) -> None:
    engine = _engine(moving, tracking=TrackingConfig())
    builder = PayloadBuilder("run1", {"target": IDS})
    payloads = []
    for result in _results(moving, engine):
        payload = builder.pose(result)
        assert payload is not None
        s = result.solution
        assert isinstance(s, PoseSolution)
        assert payload.t == s.t_s
        speed = moving.speed_at(s.t_s)
        if speed > 100.0:
            assert payload.source == "track"
            assert payload.method == "track"
            v, w = moving.velocity_at(s.t_s)
            assert payload.velocity_mm_s is not None
            assert payload.angular_rate_deg_s is not None
            assert np.linalg.norm(np.array(payload.velocity_mm_s) - v) < 0.05 * speed
            dw = np.radians(payload.angular_rate_deg_s) - w
            assert np.linalg.norm(dw) < 0.05 * np.linalg.norm(w)
            err = pose_error(moving, s.R_obj2glob, s.T_obj2glob_mm, s.t_s)[2]
            assert float(err @ np.linalg.solve(s.covariance, err)) < 30.0
        payloads.append(json.loads(payload.to_json()))
    assert [p["seq"] for p in payloads] == list(range(len(payloads)))
    assert {"velocity_mm_s", "angular_rate_deg_s", "source", "t"} <= set(payloads[-1])
    stats = engine.stats
    assert stats.solved["target"] == len(payloads)
    assert stats.track_poses["target"] >= 0.6 * len(payloads)
    assert stats.methods["track"] == stats.track_poses["target"]
    assert stats.still_cycles["target"] >= 5  # the holds before and after the move
    assert stats.track_restarts["target"] == 1


@pytest.mark.parametrize("tracking", [None, TrackingConfig(enabled=False)])
def test_without_tracking_every_pose_is_the_cycles_own(
    moving: Run, tracking: TrackingConfig | None
) -> None:
    engine = _engine(moving, tracking=tracking)
    builder = PayloadBuilder("run1", {"target": IDS})
    for result in _results(moving, engine, 15):
        assert result.source == "cycle"
        assert result.velocity_mm_s is None
        payload = builder.pose(result)
        if payload is not None:
            assert payload.method == "all_planes"
            assert payload.velocity_mm_s is None
    assert not engine.stats.track_poses


def test_a_forced_paper_method_is_not_tracked(moving: Run) -> None:
    engine = _engine(moving, method="six_point", tracking=TrackingConfig())
    results = _results(moving, engine, 10)
    assert all(r.source == "cycle" for r in results)
    assert {r.solution.method for r in results if isinstance(r.solution, PoseSolution)} == {
        "six_point"
    }


def test_track_only_poses_and_gated_planes_are_counted() -> None:
    sc = scenario(moves(500.0, 1), 2.85, outlier_probability=0.01, outlier_min_deg=0.2,
                  outlier_max_deg=3.0)
    run = simulate(sc, seed=9, visibility=flicker(0.5, 2.5, 3, 5, 9))
    engine = _engine(run, tracking=TrackingConfig(max_position_std_mm=0.5))
    builder = PayloadBuilder("run1", {"target": IDS})
    track_only = 0
    for result in _results(run, engine):
        payload = builder.pose(result)
        if payload is not None and payload.n_planes < 6:
            assert payload.source == "track"
            track_only += 1
    stats = engine.stats
    assert track_only >= 10
    assert stats.track_only_poses["target"] >= track_only
    assert stats.gated_planes["target"] >= 3
    assert stats.insufficient["target"] >= 1  # beyond the bound: nothing published


def test_the_latest_reason_for_no_pose_is_kept_per_object() -> None:
    """Health counted the refused cycles and dropped why: the engine now keeps the
    latest refusal's method and reason per object, also once poses resume."""

    def two_receivers(t: FloatArray, receiver: IntArray, tx: int, plane: int) -> NDArray[np.bool_]:
        hidden = (t >= 0.5) & (t < 0.8) & (receiver > 1)
        out: NDArray[np.bool_] = ~hidden
        return out

    run = simulate(scenario(moves(0.0), 1.2), seed=2, visibility=two_receivers)
    engine = _engine(run, tracking=TrackingConfig())
    results = _results(run, engine)
    refused = [r.solution for r in results if isinstance(r.solution, Insufficient)]
    assert refused
    assert engine.stats.insufficient == {"target": len(refused)}
    assert isinstance(results[-1].solution, PoseSolution)  # poses resumed
    latest = refused[-1]
    assert engine.stats.last_insufficient == {"target": f"{latest.method}: {latest.reason}"}
