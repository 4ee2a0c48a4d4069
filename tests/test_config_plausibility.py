"""One bad value in a calibration file is one problem, not also every transmitter's
extrinsics "missing" (a mirrored rotation gave five problems, four of them "missing")."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.test_config import TX2_ROTATION, base_text, problems_of, replace, write_config
from wmps_acq.cli import main
from wmps_acq.config import load_config

TX1_TRANSLATION = "translation_mm = [-702.5185, 2951.4057, -17.6213]"


def _calibration_file(directory: Path, tx1_rotation: str) -> Path:
    """A configuration whose extrinsics come from a calibration file, transmitter 1's
    rotation in it as given (transmitter 2's valid)."""
    text = base_text()
    for line in (
        "rotation = [[-0.8020, 0.5973, -0.0093], [-0.5973, -0.8020, 0.0078], "
        "[-0.0029, 0.0118, 0.9999]]",
        TX1_TRANSLATION,
        TX2_ROTATION,
        "translation_mm = [-42.1087, -33.7295, 7.6584]",
    ):
        text = replace(line, "")(text)
    (directory / "cal.toml").write_text(
        '[calibration]\nformat = "wmps-calibration/1"\ncreated = 2026-12-12T06:30:00Z\n'
        'software_version = "0.1.0"\nrecording = "bar.wrec"\nbar_positions = 100\n'
        "rms_residual_mm = 0.004\n\n"
        f"[[transmitters]]\nid = 1\nrotation = {tx1_rotation}\n{TX1_TRANSLATION}\n\n"
        f"[[transmitters]]\nid = 2\n{TX2_ROTATION}\n"
        "translation_mm = [-42.1087, -33.7295, 7.6584]\n",
        encoding="utf-8",
    )
    return write_config(directory, 'calibration = "cal.toml"\n' + text)


def test_one_bad_calibration_file_value_is_one_problem(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Transmitter 1's rotation a mirror (det -1) in the file: that one problem, not also
    both transmitters' rotation and translation "missing" (five problems before)."""
    good = "[[-0.8020, 0.5973, -0.0093], [-0.5973, -0.8020, 0.0078], [-0.0029, 0.0118, 0.9999]]"
    assert load_config(_calibration_file(tmp_path, good)).transmitters[1].rotation is not None
    path = _calibration_file(tmp_path, "[[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, -1.0]]")
    problems = problems_of(path)
    assert len(problems) == 1, problems
    assert problems[0][0] == "calibration"
    assert "transmitters[0].rotation" in problems[0][1]
    assert "positive determinant" in problems[0][1]
    assert main(["check-config", str(path)]) == 2
    assert "missing" not in capsys.readouterr().err


def test_a_transmitter_the_failed_file_does_not_list_is_still_missing(tmp_path: Path) -> None:
    """Only what the failed file would have supplied is spared: a transmitter it does not
    list lacks its extrinsics however the file is repaired."""
    path = _calibration_file(tmp_path, "[[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, -1.0]]")
    cal = tmp_path / "cal.toml"
    cal.write_text(cal.read_text().replace("id = 2", "id = 3"))
    keys = sorted(key for key, _ in problems_of(path))
    assert keys == [
        "calibration", "transmitters[1].rotation", "transmitters[1].translation_mm"
    ], keys


def test_a_calibration_file_that_is_no_toml_spares_every_transmitter(tmp_path: Path) -> None:
    path = _calibration_file(tmp_path, "[[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]")
    (tmp_path / "cal.toml").write_text("[[transmitters]\nid = ")
    problems = problems_of(path)
    assert [key for key, _ in problems] == ["calibration"], problems
    assert "TOML syntax error" in problems[0][1]
