"""Writing an emulator scenario for one's own cell: its problems read as the service
configuration's do, one a line, each naming the file and key, in plain words.

They were joined by "; " into one line in pydantic's words ("Field required", "Extra
inputs are not permitted"), and a scenario without ``format`` said "got None".
"""

from __future__ import annotations

import copy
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
