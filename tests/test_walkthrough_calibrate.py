"""`wmps-acq calibrate` with a ``--bar`` that names a receiver the session never
crossed: the message names it, instead of blaming the session's coverage."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.test_calibration_command import calibrate_cli, write_config
from tests.test_calibration_generator import bar_scenario, record
from wmps_acq.cli import main


@pytest.fixture(scope="module")
def session(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A short 2-transmitter session of the bar 1:1, 1:2."""
    scenario, _, _ = bar_scenario(2, 12, seed=5)
    path = tmp_path_factory.mktemp("bar") / "bar.wmpsrec"
    record(scenario, path)
    return path


@pytest.mark.parametrize(("bar", "silent"), [("1:1,1:9", "1:9"), ("2:1,1:9", "2:1 or 1:9")])
def test_a_bar_receiver_never_crossed_is_named(
    session: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str], bar: str, silent: str
) -> None:
    """1:9 is a typo for 1:2. It ended in "cannot locate every transmitter: transmitter 2
    shares at most ... bearings", as if the bar had not been moved enough."""
    config = write_config(tmp_path / "wmps.toml", 2)
    argv = ["calibrate", str(session), "--config", str(config), "--bar", bar,
            "--bar-length-mm", "1200", "-o", str(tmp_path / "out.toml")]  # fmt: skip
    assert main(argv) == 1
    err = capsys.readouterr().err.splitlines()[-1]
    assert err == (
        f"wmps-acq calibrate: --bar {bar}: no crossing of {silent} in {session} "
        "(a receiver not on the bar, or one no transmitter saw?)"
    )
    assert not (tmp_path / "out.toml").exists()


def test_the_right_bar_still_calibrates(session: Path, tmp_path: Path) -> None:
    config = write_config(tmp_path / "wmps.toml", 2)
    assert calibrate_cli(session, config, tmp_path / "out.toml") == 0
    assert (tmp_path / "out.toml").exists()
