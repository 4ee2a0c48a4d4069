"""``wmps-acq calibrate`` on an engineer's slips found by the calibration audit: a session
of too few positions (said as a transmitter pair's too few bearings), an output that is
a pipe or a device (replaced by a regular file after the whole calibration)."""

from __future__ import annotations

import os
import stat
from pathlib import Path

import pytest

from tests.test_calibration_command import calibrate_cli, write_config
from tests.test_calibration_generator import bar_scenario, record


def test_too_few_positions_are_said_to_be_too_few_positions(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # 5 dwells, each end seen with both fans by both transmitters: 10 shared bearings,
    # under the 12 a pair needs, so the chain failed first ("cannot locate every
    # transmitter: transmitter 2 shares at most 10 bearings"), as if a transmitter were
    # badly placed rather than the session short
    scenario, _, _ = bar_scenario(2, 5, seed=3)
    recording = tmp_path / "bar.wmpsrec"
    record(scenario, recording)
    out = tmp_path / "cal.toml"
    assert calibrate_cli(recording, write_config(tmp_path / "wmps.toml", 2), out) == 1
    err = capsys.readouterr().err
    assert "only 5 still bar positions with both ends seen; at least 10 are needed" in err
    assert "cannot locate" not in err
    assert not out.exists()


def test_an_output_that_is_a_pipe_is_refused_and_left_a_pipe(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    fifo = tmp_path / "out"
    os.mkfifo(fifo)
    config = write_config(tmp_path / "wmps.toml", 2)
    assert calibrate_cli(tmp_path / "none.wmpsrec", config, fifo) == 2
    err = capsys.readouterr().err
    assert f"-o {fifo}: not a regular file" in err
    assert "Traceback" not in err
    assert stat.S_ISFIFO(fifo.stat().st_mode)
