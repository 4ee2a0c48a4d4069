"""Plausibility bounds of a transmitter's calibration, and one problem per bad value.

Values of the right type that no wMPS cell has (a translation of 1e9 mm, a delta_d of
1e12 mm, 1e300 rpm, two parallel fans) were accepted by check-config with exit 0, and
the service then published poses as far off as the value, or failed every cycle. They
are refused now at their key path (exit 2), while every shipped configuration and
scenario stays valid. A calibration file with one bad value is that one problem, not
also every transmitter's extrinsics "missing".
"""

from __future__ import annotations

import math
import tomllib
from pathlib import Path

import pytest

from simulator.scenario import Scenario
from simulator.service_config import service_config_toml
from tests.test_config import (
    TX2_ROTATION,
    Edit,
    assert_refused,
    base_text,
    problems_of,
    replace,
    write_config,
)
from wmps_acq.cli import main
from wmps_acq.config import ServiceConfig, load_config
from wmps_acq.config.fields import (
    DELTA_D_RANGE_MM,
    MIN_ELEVATION_GAIN,
    MIN_FAN_ANGLE_DEG,
    SPEED_RANGE_RPM,
    WORKING_RANGE_MM,
)

REPO = Path(__file__).resolve().parents[1]
TX1_TRANSLATION = "translation_mm = [-702.5185, 2951.4057, -17.6213]"
TX1_N1 = "n1 = [0.0, 0.6826, 0.7308]"
TX1_N2 = "n2 = [-0.6476, 0.0053, -0.7620]"
TX1_DELTA_D = "delta_d_mm = 2.1509"

ABSURD = [
    ("translation 1e9", replace(TX1_TRANSLATION, "translation_mm = [1e9, 0.0, 0.0]"),
     "transmitters[0].translation_mm", "beyond 1 km"),
    ("translation 1e15", replace(TX1_TRANSLATION, "translation_mm = [0.0, 1e15, 0.0]"),
     "transmitters[0].translation_mm", "beyond 1 km"),
    ("translation 1e300", replace(TX1_TRANSLATION, "translation_mm = [1e300, 1e300, 0.0]"),
     "transmitters[0].translation_mm", "1.414e+300 mm from the origin"),
    ("delta_d 1e12", replace(TX1_DELTA_D, "delta_d_mm = 1e12"),
     "transmitters[0].delta_d_mm", "within the transmitter head"),
    ("delta_d -1e300", replace(TX1_DELTA_D, "delta_d_mm = -1e300"),
     "transmitters[0].delta_d_mm", "within the transmitter head"),
    ("speed 1e300", replace(TX1_DELTA_D, f"{TX1_DELTA_D}\nspeed_rpm = 1e300"),
     "transmitters[0].speed_rpm", "spins at 60..60000 rpm"),
    ("speed in rev/s", replace(TX1_DELTA_D, f"{TX1_DELTA_D}\nspeed_rpm = 30"),
     "transmitters[0].speed_rpm", "30 rev/s is 1800 rpm"),
    ("n2 = n1", replace(TX1_N2, "n2 = [0.0, 0.6826, 0.7308]"),
     "transmitters[0].n2", "0 deg from parallel"),
    ("n2 = -n1", replace(TX1_N2, "n2 = [0.0, -0.6826, -0.7308]"),
     "transmitters[0].n2", "0 deg from parallel"),
    ("vertical fans", lambda text: replace(TX1_N2, "n2 = [1.0, 0.0, 0.0]")(
        replace(TX1_N1, "n1 = [0.0, 1.0, 0.0]")(text)),
     "transmitters[0].n2", "elevation gain |tan(tilt1) - tan(tilt2)| is 0"),
    ("fans tilted alike", replace(TX1_N2, "n2 = [-0.6826, 0.0, 0.7308]"),
     "transmitters[0].n2", "tilted alike, measure no elevation"),
    ("n1 near the spin axis", replace(TX1_N1, "n1 = [0.0, 0.05, 0.9987]"),
     "transmitters[0].n1", "2.87 deg from the spin axis"),
    ("receiver 1e10 mm off", replace("position_mm = [74.8157, 207.2429, 0.0000]",
                                     "position_mm = [74.8157, 1e10, 0.0000]"),
     "objects[0].receivers[1].position_mm", "beyond 1 km"),
]  # fmt: skip


@pytest.mark.parametrize(("what", "edit", "key", "fragment"), ABSURD, ids=[a[0] for a in ABSURD])
def test_absurd_calibration_is_refused_at_its_key(
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    what: str,
    edit: Edit,
    key: str,
    fragment: str,
) -> None:
    assert_refused(write_config(tmp_path, edit(base_text())), key, fragment, capsys)


def test_bounds_are_where_documented(tmp_path: Path) -> None:
    """Just within each bound is valid, just beyond refused (the bounds, not the
    reproducer's numbers, decide)."""
    edge = WORKING_RANGE_MM / math.sqrt(2.0) * (1.0 - 1e-9)
    low, high = SPEED_RANGE_RPM
    tilt = math.radians(MIN_FAN_ANGLE_DEG)
    n1 = (0.0, math.cos(math.radians(40.0)), math.sin(math.radians(40.0)))

    def fans(angle: float) -> Edit:
        """n1 at 40 deg, n2 that turned by ``angle`` about x: their planes ``angle`` apart."""
        a = math.radians(40.0) + angle
        new_n2 = replace(TX1_N2, f"n2 = [0.0, {math.cos(a)!r}, {math.sin(a)!r}]")
        return lambda text: new_n2(replace(TX1_N1, f"n1 = {list(n1)}")(text))

    def gain(value: float) -> Edit:
        """n2 a quarter turn from n1 in azimuth, its tilt's tangent ``value`` below n1's:
        that elevation gain, its planes far from parallel."""
        k = math.tan(math.radians(40.0)) - value
        h = 1.0 / math.hypot(1.0, k)
        return lambda text: replace(TX1_N2, f"n2 = [{-h!r}, 0.0, {k * h!r}]")(
            replace(TX1_N1, f"n1 = {list(n1)}")(text)
        )

    def off_axis(angle: float) -> Edit:
        """n1 ``angle`` from the spin axis (n2 stays, far from it and from n1)."""
        return replace(TX1_N1, f"n1 = [0.0, {math.sin(angle)!r}, {math.cos(angle)!r}]")

    within: list[Edit] = [
        replace(TX1_TRANSLATION, f"translation_mm = [{edge!r}, {-edge!r}, 0.0]"),
        replace(TX1_DELTA_D, f"delta_d_mm = {-DELTA_D_RANGE_MM!r}"),
        replace(TX1_DELTA_D, f"{TX1_DELTA_D}\nspeed_rpm = {low!r}"),
        replace(TX1_DELTA_D, f"{TX1_DELTA_D}\nspeed_rpm = {high!r}"),
        fans(tilt * 1.001),
        gain(MIN_ELEVATION_GAIN * 1.001),
        off_axis(tilt * 1.001),
    ]
    beyond: list[tuple[str, Edit]] = [  # each refused at its own key
        ("translation_mm",
         replace(TX1_TRANSLATION, f"translation_mm = [{edge * 1.001!r}, {-edge!r}, 0.0]")),
        ("delta_d_mm", replace(TX1_DELTA_D, f"delta_d_mm = {-DELTA_D_RANGE_MM * 1.001!r}")),
        ("speed_rpm", replace(TX1_DELTA_D, f"{TX1_DELTA_D}\nspeed_rpm = {low * 0.999!r}")),
        ("speed_rpm", replace(TX1_DELTA_D, f"{TX1_DELTA_D}\nspeed_rpm = {high * 1.001!r}")),
        ("n2", fans(tilt * 0.999)),
        ("n2", gain(MIN_ELEVATION_GAIN * 0.999)),
        ("n1", off_axis(tilt * 0.999)),
    ]
    for k, edit in enumerate(within):
        load_config(write_config(tmp_path, edit(base_text()), f"within{k}.toml"))
    for k, (key, edit) in enumerate(beyond):
        problems = problems_of(write_config(tmp_path, edit(base_text()), f"beyond{k}.toml"))
        assert len(problems) == 1, problems
        assert problems[0][0] == f"transmitters[0].{key}", problems


def test_shipped_configurations_and_scenarios_stay_valid() -> None:
    assert main(["check-config", str(REPO / "deploy" / "liu2013.toml")]) == 0
    for path in sorted((REPO / "simulator" / "scenarios").glob("*.toml")):
        scenario = Scenario.load(path)
        text = service_config_toml(scenario, [{"kind": "udp", "bind": "127.0.0.1:5005"}], {})
        ServiceConfig.model_validate(tomllib.loads(text))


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
