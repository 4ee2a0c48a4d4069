"""The whole chain on a moving target: emulator frames -> assembler -> pose engine -> payloads.

No broker: the pipeline is fed the emulator's decoded datagrams at their host
times (as `replay` does). The processor clock has the scenario's offset and
drift, so this checks that every crossing's time, the pose's instant ``t`` and
the truth agree end to end, and that the payloads name their source.
"""

from __future__ import annotations

import tomllib

import numpy as np
from scipy.spatial.transform import Rotation

from drivers.base import Arrival
from simulator.emulator import Emulator
from simulator.service_config import service_config_toml
from tests.tracking_scenes import moves, scenario
from wmps_acq.config import ServiceConfig
from wmps_acq.payloads import PosePayload
from wmps_acq.protocol import Heartbeat, Hello, Sweep
from wmps_acq.protocol.decode import decode_frame
from wmps_acq.service.pipeline import Pipeline


def _play(emulator: Emulator, pipeline: Pipeline, seconds: float) -> list[PosePayload]:
    poses: list[PosePayload] = []
    for host_s, frames in emulator.events(seconds=seconds):
        decoded = map(decode_frame, frames)
        messages = [m for m in decoded if isinstance(m, Sweep | Heartbeat | Hello)]
        closed = pipeline.ingest(Arrival(host_s, "emulator", frames, messages))
        poses += pipeline.solve(closed).poses
    return poses + pipeline.solve(pipeline.flush()).poses


def test_service_tracks_a_fast_robot_move_against_truth() -> None:
    sc = scenario(moves(1000.0, 1), 2.85)
    emulator = Emulator(sc, seed=11)
    config = ServiceConfig.model_validate(tomllib.loads(service_config_toml(
        sc, [{"kind": "udp", "bind": "127.0.0.1:9"}], {"host": "127.0.0.1", "port": 1883}
    )))
    pipeline = Pipeline(config, "run", live_host_times=False)
    poses = _play(emulator, pipeline, 2.85)
    truth, clock = emulator.truth, emulator.truth.clock(1)
    assert len(poses) >= 75
    moving, ratios, errors = 0, [], []
    for p in poses:
        t = clock.true_time(p.t)
        R, T = truth.pose_at("target", t)
        speed = float(np.linalg.norm(truth.pose_at("target", t + 1e-4)[1] - T) / 1e-4)
        error = np.concatenate([
            Rotation.from_matrix(np.array(p.rotation) @ R.T).as_rotvec(),
            np.array(p.position_mm) - T,
        ])
        assert p.covariance is not None
        ratios.append(float(error @ np.linalg.solve(np.array(p.covariance), error)))
        if speed > 100.0:
            moving += 1
            assert p.source == "track"
            assert p.velocity_mm_s is not None
            assert abs(np.linalg.norm(p.velocity_mm_s) - speed) < 0.05 * speed
        # within 5 of its own sigma (the start on a moving body states a large one)
        assert np.linalg.norm(error[3:]) <= 5.0 * np.linalg.norm(p.std_position_mm), p.method
        errors.append(float(np.linalg.norm(error[3:])))
    assert moving >= 40
    # mm, every pose of the run: the static solve errs by ~6 mm at 1 m/s. (Above the
    # bench's ~0.04: the emulator's 2 ppm revolution jitter adds up to ~2.6 arcsec per
    # crossing, correlated within a revolution, and the ends of the move are included.)
    assert np.sqrt(np.mean(np.square(errors))) < 0.1
    assert np.mean(ratios) <= 9.0  # NEES: 6 when the covariances are honest
    stats = pipeline.engine.stats
    assert stats.track_poses["target"] >= moving
    assert stats.still_cycles["target"] >= 5
