"""The bar length's own uncertainty (its certificate), which every position shares.

The per-position ``--bar-sigma-mm`` averages down over the positions; an error of the
length itself does not, it scales the whole cell. Unstated, a 1200 mm bar 0.01 mm off
(8 ppm) put the audit's four-transmitter cell 9 sigma off (NEES 126 for 18 parameters)
and the poses of a target measured with it at NEES 14 per cycle; `--bar-length-std-mm`
carries it into the covariance (the extrinsics' response to the length, considered)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from tests.test_calibration_command import calibrate_cli, write_config
from tests.test_calibration_generator import BAR_MM, bar_scenario, make_scene, record
from wmps_acq.calibration import calibrate
from wmps_acq.config import read_calibration

STD_MM = 0.01


@pytest.mark.parametrize("n_control", [0, 6])
def test_a_bar_length_off_by_its_stated_sigma_is_one_sigma_off(n_control: int) -> None:
    # exact angles: the extrinsics' whole error is what the 0.01 mm off length did
    scene = make_scene(3, 40, noise_arcsec=0.0, seed=5, n_control=n_control)
    R_true, T_true = scene.truth_in_gauge()

    def nees(std_mm: float) -> float:
        problem = dataclasses.replace(
            scene.problem, bar_length_mm=BAR_MM + STD_MM, bar_length_std_mm=std_mm
        )
        result = calibrate(problem).result
        error = np.concatenate([
            np.r_[Rotation.from_matrix(result.R[k] @ R_true[k].T).as_rotvec(),
                  result.T[k] - T_true[k]]
            for k in range(len(R_true))
        ])  # fmt: skip
        C = result.extrinsic_covariance
        free = np.diag(C) > 0
        return float(error[free] @ np.linalg.solve(C[np.ix_(free, free)], error[free]))

    assert abs(nees(STD_MM) - 1.0) < 0.2  # (0.01 / 0.01)^2, to first order
    assert nees(0.0) > 50.0  # the length taken as exact


def test_the_stated_bar_length_sigma_reaches_the_file(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    scenario, R_true, T_true = bar_scenario(2, 15, seed=4)
    recording = tmp_path / "bar.wmpsrec"
    record(scenario, recording)
    config = write_config(tmp_path / "wmps.toml", 2)
    # transmitter 2 in the reference's frame: a scale error s moves it by s T
    baseline = (T_true[1] - T_true[0]) @ R_true[0]
    along = baseline / np.linalg.norm(baseline)

    def variance_along(*extra: str) -> float:
        out = tmp_path / "cal.toml"
        status = calibrate_cli(recording, config, out, *extra)
        assert status == 0, capsys.readouterr().err
        joint = read_calibration(out).extrinsic_covariance
        assert joint is not None
        return float(along @ np.array(joint.matrix)[9:12, 9:12] @ along)

    added = variance_along("--bar-length-std-mm", str(STD_MM)) - variance_along()
    scale_std = np.linalg.norm(baseline) * STD_MM / BAR_MM  # hand-computed: |T| std / L
    assert np.sqrt(added) == pytest.approx(scale_std, rel=0.05)


def test_a_negative_bar_length_sigma_is_a_bad_argument(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    config = write_config(tmp_path / "wmps.toml", 2)
    status = calibrate_cli(tmp_path / "none.wmpsrec", config, tmp_path / "out.toml",
                           "--bar-length-std-mm", "-0.01")  # fmt: skip
    assert status == 2
    assert "--bar-length-std-mm must be a finite number >= 0" in capsys.readouterr().err
