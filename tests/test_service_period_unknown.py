"""A SWEEP that carries period 0 (unknown): its angle from the configured speed, or none.

WSP/1 section 1: ``theta = omega_nominal * dt / tick_hz`` when period == 0,
omega_nominal from the transmitter's ``speed_rpm``; the contract: without
``speed_rpm`` such a sweep is discarded and counted. The assembler measures
every transmitter's period from the strobes, but must not put that in the
place of an unknown one. Checked end to end (emulator -> decoding -> pipeline
-> solver) on the seed setup with every SWEEP's period field cleared, against
the emulator's ground truth.
"""

from __future__ import annotations

import dataclasses
import tomllib
from functools import cache

import numpy as np

from simulator.emulator import Datagram, Emulator
from simulator.scenario import Scenario
from simulator.service_config import service_config_toml
from tests.service_harness import SCENARIOS, offline_pipeline, pose_errors
from wmps_acq.config import ServiceConfig
from wmps_acq.engine.pose_engine import EngineStats
from wmps_acq.protocol import Sweep, encode_message
from wmps_acq.protocol.decode import decode_frame

SECONDS = 2.0


@cache
def _scenario(clock_drift_ppm: float | None = None) -> Scenario:
    """The seed setup; with ``clock_drift_ppm``, its processor's crystal error set so and
    the transmitters' period jitter taken out (then only the crystal's error separates the
    nominal speed from the true one)."""
    data = tomllib.loads((SCENARIOS / "liu2013.toml").read_text())
    if clock_drift_ppm is not None:
        for tx in data["transmitters"]:
            tx["rate_jitter"] = 0.0
        for proc in data["processors"]:
            proc["clock_drift_ppm"] = clock_drift_ppm
    return Scenario.from_dict(data)


def _unknown_period(frame: bytes) -> bytes:
    """``frame`` with its SWEEP's period set to 0 (other frames as they are), same seq."""
    message = decode_frame(frame)
    if not isinstance(message, Sweep):
        return frame
    seq = int.from_bytes(frame[6:8], "little")
    return encode_message(dataclasses.replace(message, period=0), seq)


def _run(scenario: Scenario, speed_rpm: bool = True) -> tuple[EngineStats, int, np.ndarray]:
    """The engine's counters, the cycles closed and, per pose, its position error against
    the truth and its stated 1-sigma uncertainty (mm; two columns), for ``scenario`` with
    every period cleared and its transmitters configured with their true speeds
    (``speed_rpm``) or with none."""
    emulator = Emulator(scenario, seed=7)
    datagrams = [
        Datagram(d.host_time_s, d.processor_id, [_unknown_period(f) for f in d.frames])
        for d in emulator.datagrams(SECONDS)
    ]
    inputs = [{"kind": "udp", "bind": "127.0.0.1:0"}]
    data = tomllib.loads(service_config_toml(scenario, inputs))
    for tx in data["transmitters"]:
        if not speed_rpm:
            del tx["speed_rpm"]
    pipeline, cycles, _ = offline_pipeline(ServiceConfig.model_validate(data), datagrams)
    truth, errors = emulator.truth, []
    for pose in pipeline.solve(cycles).poses:
        R_true, T_true = truth.pose_at("target", truth.clock(1).true_time(pose.t))
        dpos = pose_errors(pose.model_dump(), R_true, T_true)[0]
        errors.append((dpos, float(np.linalg.norm(pose.std_position_mm))))
    return pipeline.engine.stats, len(cycles), np.array(errors).reshape(-1, 2)


def test_the_configured_speed_gives_the_angle_of_an_unknown_period() -> None:
    """With a crystal that keeps time, the nominal speed is the true one: every pose within
    five of its stated sigmas of the truth, as with the processor's measured periods."""
    stats, cycles, errors = _run(_scenario(clock_drift_ppm=0.0))
    assert len(errors) == cycles >= 0.9 * 30 * SECONDS - 3  # one per cycle of the 30 rev/s one
    assert stats.invalid_angle_planes == 0
    assert np.all(errors[:, 0] <= 5.0 * errors[:, 1] + 1e-3), errors


def test_the_angle_of_an_unknown_period_comes_from_the_nominal_speed() -> None:
    """A crystal 12 ppm fast (the seed setup's) cancels in dt / period, not in the nominal
    formula: every angle is 12 ppm large, which moves the target, ~3 m from the
    transmitters, by about 0.1 mm. A measured period in place of the unknown one would
    make the poses as good as with a perfect crystal."""
    exact = _run(_scenario(clock_drift_ppm=0.0))[2][:, 0]
    drifting = _run(_scenario(clock_drift_ppm=12.0))[2][:, 0]
    assert len(drifting) == len(exact)
    assert 0.1 < float(np.median(drifting)) < 0.5
    assert float(np.median(drifting)) > 3.0 * float(np.median(exact))


def test_without_a_configured_speed_an_unknown_period_is_discarded_and_counted() -> None:
    stats, cycles, errors = _run(_scenario(), speed_rpm=False)
    assert len(errors) == 0  # nothing published from discarded planes
    assert stats.invalid_angle_planes > 0
    assert cycles > 0
    assert stats.insufficient == {"target": cycles}
