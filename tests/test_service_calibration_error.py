"""The service with a calibration that is off by what it states: the poses say so.

The seed experiment's emulated run (the emulator's truth is the paper's
calibration) through the service's datagram decoding and pipeline, configured
with a calibration file in which transmitter 1 stands 0.5 mm off along x and
which states 0.5 mm as each translation's 1-sigma. The still target's poses miss
the truth by far more than their noise covariance says; with the calibration
covariance added they are consistent, as a one-sigma calibration error should
leave them. Likewise a configuration whose transmitter 1 has n2's azimuth and
delta_d off by their stated 1-sigmas (`normal_std_deg`, `delta_d_std_mm`).
"""

from __future__ import annotations

import datetime as dt
import json
import tomllib
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from simulator.emulator import Emulator
from simulator.scenario import Scenario
from simulator.service_config import service_config_toml
from tests.service_harness import SCENARIOS, offline_poses
from wmps_acq.config import (
    CalibratedTransmitter,
    CalibrationHeader,
    load_config,
    write_calibration,
)
from wmps_acq.geometry import intrinsic_directions

OFF_MM = 0.5
#: Seconds played: the target is seen by both transmitters until the board at 1 s.
PLAYED_S = 0.95


def _config_with_calibration(directory: Path, scenario: Scenario) -> Path:
    """The scenario's configuration, its extrinsics from a calibration file that moves
    transmitter 1 by `OFF_MM` along x and states `OFF_MM` as each translation's 1-sigma
    (the rotations exact)."""
    text = service_config_toml(scenario, [{"kind": "udp", "bind": "127.0.0.1:0"}])
    calibrated = []
    for t in tomllib.loads(text)["transmitters"]:
        translation = list(t["translation_mm"])
        if t["id"] == 1:
            translation[0] += OFF_MM
        calibrated.append(CalibratedTransmitter(
            id=t["id"], rotation=t["rotation"], translation_mm=translation,
            rotation_std_deg=(0.0, 0.0, 0.0), translation_std_mm=(OFF_MM,) * 3,
        ))  # fmt: skip
    header = CalibrationHeader(
        created=dt.datetime(2026, 12, 24, tzinfo=dt.UTC), software_version="test",
        recording="none", bar_positions=0, reference_transmitter=None, rms_residual_mm=0.0,
    )  # fmt: skip
    write_calibration(directory / "cal.toml", header, calibrated)
    # the extrinsics now come from the file
    kept = [
        line for line in text.splitlines()
        if not line.startswith(("rotation = ", "translation_mm = "))
    ]  # fmt: skip
    path = directory / "wmps.toml"
    path.write_text('calibration = "cal.toml"\n' + "\n".join(kept) + "\n", encoding="utf-8")
    return path


def _nees(pose: dict[str, Any], R_true: np.ndarray, T_true: np.ndarray) -> tuple[float, float]:
    """The pose error's squared Mahalanobis distance under the noise covariance alone,
    and under the noise and calibration covariances together."""
    w = Rotation.from_matrix(np.array(pose["rotation"]) @ R_true.T).as_rotvec()
    e = np.concatenate([w, np.array(pose["position_mm"]) - T_true])
    noise = np.array(pose["covariance"])
    both = noise + np.array(pose["calibration_covariance"])
    return float(e @ np.linalg.solve(noise, e)), float(e @ np.linalg.solve(both, e))


def _service_nees(
    configured: Callable[[Path, Scenario], Path], directory: Path, method: str
) -> tuple[list[float], list[float]]:
    """The seed run's poses through the service with the configuration ``configured``
    writes and ``method`` forced: each pose's NEES under its noise covariance alone, and
    under the noise and calibration covariances together."""
    scenario = Scenario.load(SCENARIOS / "liu2013.toml")
    loaded = load_config(configured(directory, scenario))
    config = loaded.model_copy(
        update={"solver": loaded.solver.model_copy(update={"method": method})}
    )
    emulator = Emulator(scenario)
    poses, _ = offline_poses(config, list(emulator.datagrams(PLAYED_S)))
    assert len(poses) >= 20
    noise_only, with_calibration = [], []
    for payload in poses:
        pose = json.loads(payload.to_json())
        assert pose["method"] == ("all_planes" if method == "auto" else method)
        t_true = emulator.truth.clock(1).true_time(pose["t"])
        a, b = _nees(pose, *emulator.truth.pose_at("target", t_true))
        noise_only.append(a)
        with_calibration.append(b)
    return noise_only, with_calibration


@pytest.mark.parametrize("method", ["auto", "conventional", "six_point"])
def test_a_calibration_off_by_its_stated_sigma_is_covered(tmp_path: Path, method: str) -> None:
    """The default estimator and two of the paper's methods (their poses' calibration
    covariance is each method's own response)."""
    noise_only, with_calibration = _service_nees(_config_with_calibration, tmp_path, method)
    # measured: noise alone median 58 (conventional 47, six_point 38); with both 2.3 (2.6,
    # 2.0): the stated 1-sigma covers all six translations, and the error lies along one
    assert np.median(noise_only) > 30.0
    assert np.median(with_calibration) < 12.0


#: Transmitter 1's n2 turned about the spin axis (its azimuth) by this much (arcsec) and
#: its delta_d off by `DELTA_D_OFF_MM` in the configuration, each stated as its 1-sigma.
AZIMUTH_OFF_ARCSEC = 10.0
DELTA_D_OFF_MM = 0.02


def _config_with_intrinsics_off(directory: Path, scenario: Scenario) -> Path:
    """The scenario's configuration with transmitter 1's n2 azimuth and delta_d off by
    what its ``normal_std_deg`` and ``delta_d_std_mm`` state."""
    text = service_config_toml(scenario, [{"kind": "udp", "bind": "127.0.0.1:0"}])
    first = tomllib.loads(text)["transmitters"][0]
    normals = np.array([[first["n1"], first["n2"]]], dtype=np.float64)
    normals /= np.linalg.norm(normals, axis=-1, keepdims=True)
    azimuth = intrinsic_directions(normals)[0, 2]
    n2 = normals[0, 1] + np.radians(AZIMUTH_OFF_ARCSEC / 3600) * azimuth
    old = f"n2 = {first['n2']}\ndelta_d_mm = {first['delta_d_mm']}\n"
    assert old in text
    new = (
        f"n2 = {n2.tolist()}\ndelta_d_mm = {first['delta_d_mm'] + DELTA_D_OFF_MM}\n"
        f"normal_std_deg = [0.0, 0.0, {AZIMUTH_OFF_ARCSEC / 3600}]\n"
        f"delta_d_std_mm = {DELTA_D_OFF_MM}\n"
    )
    path = directory / "wmps.toml"
    path.write_text(text.replace(old, new, 1), encoding="utf-8")
    return path


@pytest.mark.parametrize("method", ["auto", "conventional"])
def test_intrinsics_off_by_their_stated_sigma_are_covered(tmp_path: Path, method: str) -> None:
    noise_only, with_calibration = _service_nees(_config_with_intrinsics_off, tmp_path, method)
    # measured: noise alone median 282 (conventional 195); with both 5.4 (5.3)
    assert np.median(noise_only) > 30.0
    assert np.median(with_calibration) < 12.0
