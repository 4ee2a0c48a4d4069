"""Writing an emulator scenario for one's own cell: its problems read as the service
configuration's do, one a line, each naming the file and key, in plain words.

They were joined by "; " into one line in pydantic's words ("Field required", "Extra
inputs are not permitted"), and a scenario without ``format`` said "got None".
"""

from __future__ import annotations

import copy
import itertools
import json
import tomllib
from pathlib import Path
from typing import Any

import pytest

from simulator import Scenario
from wmps_acq.cli import main
from wmps_acq.errors import ConfigError

SEED = Path(__file__).resolve().parents[1] / "simulator" / "scenarios" / "liu2013.toml"
BASE: dict[str, Any] = tomllib.loads(SEED.read_text(encoding="utf-8"))


def _problems(data: dict[str, Any]) -> list[str]:
    with pytest.raises(ConfigError) as caught:
        Scenario.from_dict(data, source="cell.toml")
    return str(caught.value).splitlines()


def test_a_misspelt_key_is_two_problems_each_on_its_line() -> None:
    data = copy.deepcopy(BASE)
    data["transmitters"][0]["rev_per_sec"] = data["transmitters"][0].pop("rev_per_s")
    data["noise"]["angle_sigma_arcsecs"] = 2.0
    assert _problems(data) == [
        "cell.toml: noise.angle_sigma_arcsecs: unknown key (a typo?)",
        "cell.toml: transmitters[0].rev_per_s: required key missing",
        "cell.toml: transmitters[0].rev_per_sec: unknown key (a typo?)",
    ]


def test_a_scenario_without_format_says_the_key_is_missing() -> None:
    data = copy.deepcopy(BASE)
    del data["format"]
    assert _problems(data) == ["cell.toml: format: required key missing (format = 'wmps-sim/1')"]


def test_the_command_prints_each_problem_on_a_line_of_its_own(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = tmp_path / "cell.toml"
    path.write_text(
        SEED.read_text(encoding="utf-8").replace("rev_per_s = 30.0", "rev_per_sec = 30.0"),
        encoding="utf-8",
    )
    assert main(["sim", str(path), "--fast", "--seconds", "0.1"]) == 2
    assert capsys.readouterr().err.splitlines() == [
        f"wmps-acq: {path}: transmitters[0].rev_per_s: required key missing",
        f"wmps-acq: {path}: transmitters[0].rev_per_sec: unknown key (a typo?)",
    ]


def _simulated_for(tmp_path: Path, shipped: str, duration_s: float, instead_s: float) -> Path:
    """`wmps-acq sim` (fast) of a shipped scenario whose ``duration_s`` is ``instead_s``;
    its truth file."""
    text = SEED.with_name(shipped).read_text(encoding="utf-8")
    assert f"duration_s = {duration_s}" in text
    path = tmp_path / shipped
    path.write_text(
        text.replace(f"duration_s = {duration_s}", f"duration_s = {instead_s}"), encoding="utf-8"
    )
    truth = tmp_path / "truth.jsonl"
    assert main(["sim", str(path), "--fast", "--truth", str(truth)]) == 0
    return truth


def test_a_bar_session_cut_short_by_its_duration_is_noted(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """The shipped session's 30 positions need 168 s; written with 20 s (the dwells alone,
    30 x 1.5 s, would take 45) it recorded a handful, which `calibrate` then refused as
    too few, with nothing said while recording."""
    truth = _simulated_for(tmp_path, "scale-bar.toml", 168.0, 20.0)
    # the positions held to the end of their 1.5 s dwell, counted from the truth samples
    # (50 Hz): runs of unchanged bar positions a dwell long (to 1.5 samples), by 20 s
    rows = [json.loads(line) for line in truth.read_text().splitlines()[1:]]
    dwell = 1.5 - 1.5 / 50
    held, run_start = 0, rows[0]
    for previous, row in itertools.pairwise(rows):
        if row["position_mm"] != previous["position_mm"]:
            held += previous["t"] - run_start["t"] >= dwell
            run_start = row
    held += rows[-1]["t"] - run_start["t"] >= dwell
    assert 0 < held < 30
    notes = [line for line in capsys.readouterr().err.splitlines() if "note:" in line]
    assert len(notes) == 1
    assert notes[0].startswith(
        f"wmps-acq sim: note: scale_bar: {held} of its 30 positions are held within the "
        "run's 20 s"
    )


@pytest.mark.parametrize("shipped", ["scale-bar.toml", "moving-robot.toml"])
def test_a_motion_that_fits_its_duration_says_nothing(
    shipped: str, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["sim", str(SEED.with_name(shipped)), "--fast"]) == 0
    assert "note:" not in capsys.readouterr().err


def test_a_robot_cut_short_before_its_last_waypoint_is_noted(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """The shipped robot's tour ends back at its first waypoint; written with 8 s of its
    40 the run ended mid-tour, with nothing said: the truth's last pose is not the last
    waypoint's, and the note says when it would have been reached."""
    scenario = tomllib.loads(SEED.with_name("moving-robot.toml").read_text(encoding="utf-8"))
    [robot] = [o for o in scenario["objects"] if o["motion"]["type"] == "waypoints"]
    truth = _simulated_for(tmp_path, "moving-robot.toml", 40.0, 8.0)
    last = [json.loads(line) for line in truth.read_text().splitlines()[1:]][-1]
    goal = robot["motion"]["waypoints"][-1]["position_mm"]
    assert max(abs(a - b) for a, b in zip(last["position_mm"], goal, strict=True)) > 10.0
    notes = [line for line in capsys.readouterr().err.splitlines() if "note:" in line]
    assert len(notes) == 1
    assert notes[0].startswith(
        f"wmps-acq sim: note: {robot['name']}: the run's 8 s end before its last waypoint is "
        "reached (at "
    )
