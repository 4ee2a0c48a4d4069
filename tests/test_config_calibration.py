"""The calibration file: exact round trip, and how a configuration loads it."""

from __future__ import annotations

import datetime as dt
import json
import tomllib
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pydantic import ValidationError
from scipy.spatial.transform import Rotation as ScipyRotation

from tests.test_config import INPUTS, replace, write_config
from wmps_acq.cli import main
from wmps_acq.config import (
    CalibratedTransmitter,
    CalibrationFile,
    CalibrationHeader,
    ConfigFileError,
    JointCovariance,
    load_config,
    read_calibration,
    write_calibration,
)
from wmps_acq.config.toml_file import toml_table
from wmps_acq.errors import ConfigError
from wmps_acq.geometry import FloatArray

AWKWARD = 'bar "A"\\run\n2\ttab \u00e9\u4e2d\U0001f600\x7f'


def header(**changes: object) -> CalibrationHeader:
    values: dict[str, object] = {
        "created": dt.datetime(2026, 12, 12, 6, 30, 1, 123456, tzinfo=dt.UTC),
        "software_version": "0.1.0",
        "recording": "bar-session.wmpsrec",
        "bar_positions": 150,
        "reference_transmitter": 1,
        "rms_residual_mm": 0.1 + 0.2,
    }
    values.update(changes)
    return CalibrationHeader.model_validate(values)


def calibrated(tx_id: int, seed: int, **extra: object) -> CalibratedTransmitter:
    rng = np.random.default_rng(seed)
    R = ScipyRotation.random(random_state=seed).as_matrix()
    return CalibratedTransmitter.model_validate(
        {
            "id": tx_id,
            "rotation": R.tolist(),
            "translation_mm": (rng.normal(size=3) * 3000.0).tolist(),
            "rotation_std_deg": [1e-300, 5e-324, 0.0015],
            "translation_std_mm": [0.01, 1e16, 123456.789e10],
            **extra,
        }
    )


def test_round_trip_is_exact(tmp_path: Path) -> None:
    path = tmp_path / "cal.toml"
    h = header(recording=AWKWARD)
    transmitters = [
        calibrated(1, seed=1),
        calibrated(2, seed=2, n1=[0.0, 0.6, 0.8], n2=[-0.6, 0.0, -0.8], delta_d_mm=2.15),
    ]
    write_calibration(path, h, transmitters)
    read = read_calibration(path)
    assert read == CalibrationFile(calibration=h, transmitters=tuple(transmitters))
    assert read.calibration.recording == AWKWARD
    text = path.read_text(encoding="utf-8")
    write_calibration(path, read.calibration, read.transmitters)
    assert path.read_text(encoding="utf-8") == text  # stable: rewriting changes nothing
    raw = tomllib.loads(text)
    assert raw["calibration"]["format"] == "wmps-calibration/1"
    assert "reference_transmitter" in raw["calibration"]
    assert "n1" not in raw["transmitters"][0]  # absent optional keys are not written


def test_gauge_by_control_points_has_no_reference_transmitter(tmp_path: Path) -> None:
    path = tmp_path / "cal.toml"
    write_calibration(path, header(reference_transmitter=None), [calibrated(1, seed=3)])
    assert read_calibration(path).calibration.reference_transmitter is None


@pytest.mark.parametrize(
    ("old", "new", "key", "fragment"),
    [
        (
            'format = "wmps-calibration/1"',
            'format = "wmps-calibration/9"',
            "calibration.format",
            "unsupported format",
        ),
        ("id = 2", "id = 1", "transmitters", "duplicate transmitter id(s) [1]"),
        ("bar_positions = 150", "bar_positions = -1", "calibration.bar_positions",
         "expected a number >= 0, got -1"),
        ("id = 2", "id = 2\nspin = 3", "transmitters[1].spin", "unknown key"),
        ("created = 2026-12-12T06:30:01.123456+00:00", "created = 5", "calibration.created",
         "expected a TOML date-time, got 5"),
        ("created = 2026-12-12T06:30:01.123456+00:00", 'created = "2026-12-12"',
         "calibration.created", "expected a TOML date-time, got the string '2026-12-12'"),
    ],
)
def test_bad_calibration_file(tmp_path: Path, old: str, new: str, key: str, fragment: str) -> None:
    path = tmp_path / "cal.toml"
    write_calibration(path, header(), [calibrated(1, seed=1), calibrated(2, seed=2)])
    path.write_text(replace(old, new)(path.read_text(encoding="utf-8")), encoding="utf-8")
    with pytest.raises(ConfigFileError) as caught:
        read_calibration(path)
    assert caught.value.source == str(path)
    assert any(k == key and fragment in m for k, m in caught.value.problems), caught.value.problems


INTRINSICS = """
[[transmitters]]
id = 1
n1 = [0.0, 0.6826, 0.7308]
n2 = [-0.6476, 0.0053, -0.7620]
delta_d_mm = 2.1509
speed_rpm = 1800

[[transmitters]]
id = 2
n1 = [0.0, 0.7423, 0.6701]
n2 = [-0.7068, 0.0003, -0.7074]
delta_d_mm = 1.1920
"""


def calibrated_config(directory: Path, transmitters: list[CalibratedTransmitter]) -> Path:
    """A configuration in `directory`/conf naming ../cal/cal.toml (relative path)."""
    (directory / "cal").mkdir()
    (directory / "conf").mkdir()
    write_calibration(directory / "cal" / "cal.toml", header(), transmitters)
    text = 'calibration = "../cal/cal.toml"\n' + INPUTS + INTRINSICS
    return write_config(directory / "conf", text)


def test_extrinsics_come_from_the_calibration_relative_to_the_config(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    cal = [calibrated(1, seed=1), calibrated(2, seed=2, delta_d_mm=1.25)]
    path = calibrated_config(tmp_path, cal)
    monkeypatch.chdir(tmp_path / "cal")  # the working directory must not matter
    config = load_config(path)
    for t, c in zip(config.transmitters, cal, strict=True):
        assert (t.rotation, t.translation_mm) == (c.rotation, c.translation_mm)
    assert config.transmitters[0].delta_d_mm == 2.1509  # not refined: the config's
    assert config.transmitters[1].delta_d_mm == 1.25  # refined: the calibration's
    assert config.transmitters[0].speed_rpm == 1800.0
    assert config.calibration == str(tmp_path / "cal" / "cal.toml")
    np.testing.assert_array_equal(
        config.transmitter_models()[0].T_tx2glob_mm, cal[0].translation_mm
    )


def test_extrinsics_in_both_places(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = calibrated_config(tmp_path, [calibrated(1, seed=1), calibrated(2, seed=2)])
    text = path.read_text(encoding="utf-8").replace(
        "delta_d_mm = 1.1920", "delta_d_mm = 1.1920\ntranslation_mm = [0.0, 0.0, 0.0]"
    )
    path.write_text(text, encoding="utf-8")
    with pytest.raises(ConfigFileError) as caught:
        load_config(path)
    [(key, message)] = caught.value.problems
    assert key == "transmitters[1].translation_mm"
    assert "given here and in the calibration file" in message
    assert main(["check-config", str(path)]) == 2
    assert "transmitters[1].translation_mm" in capsys.readouterr().err


def test_the_stated_uncertainty_comes_with_the_extrinsics(tmp_path: Path) -> None:
    """The file's 1-sigmas reach the geometry in radians and mm; a transmitter the file
    states none for may state its own in the configuration; one part stated alone
    leaves the other exact."""
    cal = [
        calibrated(1, seed=1, rotation_std_deg=[0.001, 0.002, 0.003],
                   translation_std_mm=[0.01, 0.02, 0.03]),
        calibrated(2, seed=2, rotation_std_deg=None, translation_std_mm=None),
    ]  # fmt: skip
    path = calibrated_config(tmp_path, cal)
    text = path.read_text(encoding="utf-8").replace(
        "delta_d_mm = 1.1920", "delta_d_mm = 1.1920\ntranslation_std_mm = [0.1, 0.2, 0.3]"
    )
    path.write_text(text, encoding="utf-8")
    first, second = load_config(path).transmitter_models()
    assert first.extrinsic_covariance is not None
    expected = np.array([*np.radians([0.001, 0.002, 0.003]), 0.01, 0.02, 0.03])
    np.testing.assert_allclose(first.extrinsic_covariance, np.diag(expected**2), rtol=1e-14)
    assert second.extrinsic_covariance is not None
    np.testing.assert_allclose(
        second.extrinsic_covariance, np.diag([0.0, 0.0, 0.0, 0.01, 0.04, 0.09]), rtol=1e-15
    )
    # 1-sigmas without a covariance, from a calibration file: warned of (a bundle's are
    # correlated, and taken as uncorrelated they overstate the poses' uncertainty)
    [warning] = load_config(path).warnings()
    assert warning.startswith("transmitter(s) [1, 2]: 1-sigmas without their covariance")
    assert "calibrate again to write the covariance" in warning
    path.write_text(text.replace("translation_std_mm = [0.1, 0.2, 0.3]", ""), encoding="utf-8")
    assert load_config(path).transmitter_models()[1].extrinsic_covariance is None


def _correlated(std: FloatArray) -> list[list[float]]:
    """A valid 6x6 covariance with 1-sigmas ``std``: rotation about z and T_x correlated."""
    correlation = np.eye(6)
    correlation[2, 3] = correlation[3, 2] = -0.9
    covariance: list[list[float]] = (correlation * np.outer(std, std)).tolist()
    return covariance


def test_a_stated_covariance_is_taken_whole_and_must_be_one(tmp_path: Path) -> None:
    std = np.array([*np.radians([0.001, 0.002, 0.003]), 0.01, 0.02, 0.03])
    full = _correlated(std)
    cal = [
        calibrated(1, seed=1, rotation_std_deg=np.degrees(std[:3]).tolist(),
                   translation_std_mm=std[3:].tolist(), extrinsic_covariance=full),
        calibrated(2, seed=2, rotation_std_deg=None, translation_std_mm=None),
    ]  # fmt: skip
    first = load_config(calibrated_config(tmp_path, cal)).transmitter_models()[0]
    np.testing.assert_array_equal(first.extrinsic_covariance, np.array(full))
    with pytest.raises(ValidationError, match="not the roots of extrinsic_covariance"):
        calibrated(1, seed=1, translation_std_mm=[0.01, 0.02, 0.04], extrinsic_covariance=full,
                   rotation_std_deg=np.degrees(std[:3]).tolist())  # fmt: skip
    bad = np.array(full)
    bad[2, 3] = bad[3, 2] = -1.1 * std[2] * std[3]  # a correlation beyond 1
    with pytest.raises(ValidationError, match="positive semi-definite"):
        calibrated(1, seed=1, rotation_std_deg=None, translation_std_mm=None,
                   extrinsic_covariance=bad.tolist())  # fmt: skip
    bad[2, 3] = 0.0  # one half of the pair changed
    with pytest.raises(ValidationError, match="symmetric"):
        calibrated(1, seed=1, rotation_std_deg=None, translation_std_mm=None,
                   extrinsic_covariance=bad.tolist())  # fmt: skip


def test_a_stated_uncertainty_in_both_places_or_negative(tmp_path: Path) -> None:
    path = calibrated_config(tmp_path, [calibrated(1, seed=1), calibrated(2, seed=2)])
    text = path.read_text(encoding="utf-8")
    path.write_text(
        text.replace("delta_d_mm = 1.1920", "delta_d_mm = 1.1920\nrotation_std_deg = [0, 0, 0]"),
        encoding="utf-8",
    )
    with pytest.raises(ConfigFileError) as caught:
        load_config(path)
    [(key, message)] = caught.value.problems
    assert key == "transmitters[1].rotation_std_deg"
    assert "given here and in the calibration file" in message
    write_calibration(
        tmp_path / "cal" / "cal.toml", header(),
        [calibrated(1, seed=1), calibrated(2, seed=2, rotation_std_deg=None)],
    )  # fmt: skip
    path.write_text(text.replace("delta_d_mm = 1.1920", "delta_d_mm = 1.1920\n"
                                 "rotation_std_deg = [0.1, -0.1, 0]"), encoding="utf-8")
    with pytest.raises(ConfigFileError) as caught:
        load_config(path)
    [(key, message)] = caught.value.problems
    assert key == "transmitters[1].rotation_std_deg[1]"
    assert "-0.1" in message


def test_a_problem_of_a_value_from_the_calibration_file_says_so(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """The calibration file states transmitter 2's 1-sigmas, the configuration a
    covariance they are not the roots of: the 1-sigmas are named as the calibration
    file's (the configuration does not hold them)."""
    cal = [calibrated(1, seed=1),
           calibrated(2, seed=2, rotation_std_deg=[0.001] * 3, translation_std_mm=[0.01] * 3)]
    path = calibrated_config(tmp_path, cal)
    own = _correlated(np.array([*np.radians([0.002] * 3), 0.02, 0.02, 0.02]))
    text = path.read_text(encoding="utf-8")
    path.write_text(text.replace("delta_d_mm = 1.1920", f"delta_d_mm = 1.1920\n"
                                 f"extrinsic_covariance = {own}"), encoding="utf-8")  # fmt: skip
    with pytest.raises(ConfigFileError) as caught:
        load_config(path)
    origin = f"(from the calibration file {tmp_path / 'cal' / 'cal.toml'})"
    keys = [key for key, _ in caught.value.problems]
    assert keys == [f"transmitters[1].rotation_std_deg {origin}",
                    f"transmitters[1].translation_std_mm {origin}"]  # fmt: skip
    assert main(["check-config", str(path)]) == 2
    assert f"transmitters[1].translation_std_mm {origin}: [0.01, 0.01, 0.01] are not" in (
        capsys.readouterr().err
    )
    # the file's joint table beside the configuration's own covariance of transmitter 2
    joint = _joint((1, 2), seed=4)
    for tid in (1, 2):
        rotation, translation = _roots(joint.block(tid))
        cal[tid - 1] = calibrated(tid, seed=tid, rotation_std_deg=rotation,
                                  translation_std_mm=translation)  # fmt: skip
    write_calibration(tmp_path / "cal" / "cal.toml", header(), cal, joint)
    path.write_text(text.replace("delta_d_mm = 1.1920", f"delta_d_mm = 1.1920\n"
                                 f"extrinsic_covariance = {joint.block(2).tolist()}"),
                    encoding="utf-8")  # fmt: skip
    with pytest.raises(ConfigFileError) as caught:
        load_config(path)
    [(key, message)] = caught.value.problems
    assert key == "transmitters[1].extrinsic_covariance"  # the configuration's own
    table = f"[extrinsic_covariance] of the calibration file {tmp_path / 'cal' / 'cal.toml'}"
    assert message == f"given here and in {table} (which holds this transmitter's)"


def test_a_calibration_files_key_inside_an_environment_list_names_the_file(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """``WMPS_TRANSMITTERS`` sets the list whole, the calibration file fills each entry's
    extrinsics and 1-sigmas in: a problem of the file's value names the file, the most
    specific source, not the variable."""
    cal = [calibrated(1, seed=1),
           calibrated(2, seed=2, rotation_std_deg=[0.001] * 3, translation_std_mm=[0.01] * 3)]
    path = calibrated_config(tmp_path, cal)
    own = _correlated(np.array([*np.radians([0.002] * 3), 0.02, 0.02, 0.02]))
    table = tomllib.loads(path.read_text(encoding="utf-8"))["transmitters"]
    table[1]["extrinsic_covariance"] = own
    monkeypatch.setenv("WMPS_TRANSMITTERS", json.dumps(table))
    with pytest.raises(ConfigFileError) as caught:
        load_config(path)
    keys = [key for key, _ in caught.value.problems]
    origin = f"(from the calibration file {tmp_path / 'cal' / 'cal.toml'})"
    assert f"transmitters[1].rotation_std_deg {origin}" in keys


def test_a_value_in_both_places_keeps_the_configurations_and_refined_ones_replace_it(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """The configuration's value of a key the file states too stays (the conflict is
    reported where it was given, so a later problem quotes the value that is there);
    refined intrinsics and their 1-sigmas replace the configured (a maker's) ones."""
    cal = [calibrated(1, seed=1),
           calibrated(2, seed=2, n1=[0.0, 0.7423, 0.6701], n2=[-0.7068, 0.0003, -0.7074],
                      delta_d_mm=1.19, normal_std_deg=[0.001] * 3, delta_d_std_mm=0.01)]
    path = calibrated_config(tmp_path, cal)
    text = path.read_text(encoding="utf-8")
    maker = "delta_d_mm = 1.1920\nnormal_std_deg = [0.002, 0.002, 0.002]\ndelta_d_std_mm = 0.1"
    path.write_text(text.replace("delta_d_mm = 1.1920", maker), encoding="utf-8")
    loaded = load_config(path)
    second = loaded.transmitters[1]
    assert (second.delta_d_mm, second.normal_std_deg, second.delta_d_std_mm) == (
        1.19, (0.001, 0.001, 0.001), 0.01
    )
    # said, as the maker's values no longer count
    refined = "n1, n2, delta_d_mm, normal_std_deg, delta_d_std_mm"
    assert loaded.refined_from_calibration == (
        f"transmitter 2: the calibration file's refined {refined} replace the configured "
        f"{refined}",
    )
    assert main(["check-config", str(path)]) == 0
    assert "intrinsics: transmitter 2: the calibration file's refined" in (
        capsys.readouterr().out
    )
    # the configuration's own 1-sigmas and the covariance they are the roots of: only the
    # two conflicts, no disagreement of the file's 1-sigmas with that covariance
    own = np.diag([*np.radians([0.5] * 3) ** 2, 0.01, 0.01, 0.01]).tolist()
    stated = (f"delta_d_mm = 1.1920\nrotation_std_deg = [0.5, 0.5, 0.5]\n"
              f"translation_std_mm = [0.1, 0.1, 0.1]\nextrinsic_covariance = {own}")  # fmt: skip
    path.write_text(text.replace("delta_d_mm = 1.1920", stated), encoding="utf-8")
    with pytest.raises(ConfigFileError) as caught:
        load_config(path)
    assert [key for key, _ in caught.value.problems] == [
        "transmitters[1].rotation_std_deg", "transmitters[1].translation_std_mm"
    ]
    assert all("given here and in the calibration file" in m for _, m in caught.value.problems)


def test_calibration_ids_must_match(tmp_path: Path) -> None:
    path = calibrated_config(tmp_path, [calibrated(1, seed=1), calibrated(3, seed=3)])
    with pytest.raises(ConfigFileError) as caught:
        load_config(path)
    messages = dict(caught.value.problems)
    assert "[2]" in messages["calibration"]  # configured, not calibrated
    assert "[3]" in messages["calibration"]  # calibrated, not configured
    assert "missing" in messages["transmitters[1].rotation"]


def test_a_transmitter_added_since_the_calibration_is_no_problem_for_calibrate(
    tmp_path: Path,
) -> None:
    """The cell gained transmitter 2 after the file (of transmitter 1) was made: `run`
    refuses the configuration, `calibrate` (no extrinsics required) loads it, with
    transmitter 1's extrinsics from the file and none for the new one (it exited 2)."""
    first = calibrated(1, seed=1)
    path = calibrated_config(tmp_path, [first])
    with pytest.raises(ConfigFileError) as caught:
        load_config(path)
    cal = tmp_path / "cal" / "cal.toml"
    assert caught.value.problems == [
        ("calibration", f"transmitter ids do not match: not calibrated in {cal}: [2]"),
        ("transmitters[1].rotation", "missing (give it here or in the calibration file)"),
        ("transmitters[1].translation_mm", "missing (give it here or in the calibration file)"),
    ]
    config = load_config(path, require_extrinsics=False)
    assert config.transmitters[0].rotation == first.rotation
    assert config.transmitters[0].translation_mm == first.translation_mm
    assert config.transmitters[1].rotation is None


def test_missing_or_broken_calibration_file(tmp_path: Path) -> None:
    path = calibrated_config(tmp_path, [calibrated(1, seed=1), calibrated(2, seed=2)])
    cal = tmp_path / "cal" / "cal.toml"
    cal.write_text(cal.read_text(encoding="utf-8").replace("id = 2", "id = 2\nspin = 1"), "utf-8")
    with pytest.raises(ConfigFileError) as caught:
        load_config(path)
    assert any(
        k == "calibration" and str(cal) in m and "transmitters[1].spin" in m
        for k, m in caught.value.problems
    )
    cal.unlink()
    with pytest.raises(ConfigFileError) as caught:
        load_config(path)
    assert ("calibration", f"file not found: {cal}") in caught.value.problems


def test_calibrate_command_may_load_a_config_without_extrinsics(tmp_path: Path) -> None:
    path = write_config(tmp_path, INPUTS + INTRINSICS)
    with pytest.raises(ConfigFileError) as caught:
        load_config(path)
    assert [key for key, _ in caught.value.problems] == [
        f"transmitters[{i}].{name}" for i in (0, 1) for name in ("rotation", "translation_mm")
    ]
    config = load_config(path, require_extrinsics=False)
    assert config.transmitters[1].rotation is None
    with pytest.raises(ConfigError, match="no extrinsics"):
        config.transmitter_models()


finite = st.floats(allow_nan=False, allow_infinity=False)


@settings(
    max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(
    translation=st.tuples(finite, finite, finite),
    recording=st.text(st.characters(codec="utf-8"), max_size=40),
    rms=st.floats(min_value=0.0, allow_infinity=False),
    quaternion=st.tuples(*[st.floats(-1.0, 1.0)] * 4).filter(
        lambda q: sum(x * x for x in q) > 0.01
    ),
)
def test_round_trip_is_exact_for_any_values(
    tmp_path: Path,
    translation: tuple[float, float, float],
    recording: str,
    rms: float,
    quaternion: tuple[float, float, float, float],
) -> None:
    R = ScipyRotation.from_quat(quaternion).as_matrix()
    t = CalibratedTransmitter.model_validate(
        {"id": 7, "rotation": R.tolist(), "translation_mm": translation}
    )
    h = header(recording=recording, rms_residual_mm=rms)
    path = tmp_path / "cal.toml"
    write_calibration(path, h, [t])
    assert read_calibration(path) == CalibrationFile(calibration=h, transmitters=(t,))


def test_a_calibration_file_still_to_be_made_is_fine_without_required_extrinsics(
    tmp_path: Path,
) -> None:
    """`calibrate` reads a configuration naming the file it is about to write."""
    text = (Path(__file__).parent / "data" / "contract-example.toml").read_text()
    text = text.replace("rotation = [[-0.8020", "# rotation = [[-0.8020").replace(
        "translation_mm = [-702", "# translation_mm = [-702"
    )
    path = tmp_path / "config.toml"
    path.write_text('calibration = "cal.toml"\n' + text)
    config = load_config(path, require_extrinsics=False)
    assert config.transmitters[0].rotation is None
    with pytest.raises(ConfigFileError, match="calibration: file not found"):
        load_config(path)


def _joint(ids: tuple[int, ...], seed: int) -> JointCovariance:
    """A valid joint covariance of ``ids``, correlated within and between transmitters."""
    B = np.random.default_rng(seed).normal(size=(6 * len(ids), 3))
    scale = np.tile([1e-5, 1e-5, 1e-5, 0.01, 0.01, 0.01], len(ids))
    matrix = (B @ B.T + 0.1 * np.eye(6 * len(ids))) * np.outer(scale, scale)
    return JointCovariance(transmitters=ids, matrix=matrix.tolist())


def _roots(block: FloatArray) -> tuple[list[float], list[float]]:
    std = np.sqrt(np.diag(block))
    return np.degrees(std[:3]).tolist(), std[3:].tolist()


def test_the_joint_covariance_comes_from_the_file_in_any_order(tmp_path: Path) -> None:
    joint = _joint((2, 1), seed=4)  # the file's order need not be the configuration's
    cal = []
    for tid, seed in ((1, 1), (2, 2)):
        rotation, translation = _roots(joint.block(tid))
        cal.append(calibrated(tid, seed=seed, rotation_std_deg=rotation,
                              translation_std_mm=translation))  # fmt: skip
    path = calibrated_config(tmp_path, cal)
    write_calibration(tmp_path / "cal" / "cal.toml", header(), cal, joint)
    assert read_calibration(tmp_path / "cal" / "cal.toml").extrinsic_covariance == joint
    assert load_config(path).warnings() == []  # the covariance comes with the 1-sigmas
    array = load_config(path).transmitter_array()
    assert array.calibration_factor is not None
    order = np.r_[6:12, 0:6]  # the configuration's transmitter 1 is the joint's second
    np.testing.assert_allclose(
        array.calibration_factor @ array.calibration_factor.T,
        np.array(joint.matrix)[np.ix_(order, order)],
        rtol=1e-9, atol=1e-20,
    )  # fmt: skip


def test_a_joint_covariance_must_agree_with_the_transmitters(tmp_path: Path) -> None:
    joint = _joint((1, 2), seed=5)
    rotation, _ = _roots(joint.block(1))
    own = _correlated(np.array([*np.radians([0.001] * 3), 0.01, 0.01, 0.01]))
    bad = [
        calibrated(1, seed=1, rotation_std_deg=rotation, translation_std_mm=[0.1, 0.1, 0.1]),
        calibrated(2, seed=2, rotation_std_deg=None, translation_std_mm=None,
                   extrinsic_covariance=own),
    ]  # fmt: skip
    with pytest.raises(ValidationError) as caught:
        CalibrationFile(calibration=header(), transmitters=tuple(bad), extrinsic_covariance=joint)
    text = str(caught.value)
    assert "transmitters.0.translation_std_mm" in text
    assert "not the roots of this transmitter's block of [extrinsic_covariance]'s diagonal" in text
    assert "transmitters.1.extrinsic_covariance" in text
    assert "given here and in [extrinsic_covariance]" in text
    unknown = r"transmitter\(s\) \[3\] not in \[\[transmitters\]\]"
    with pytest.raises(ValidationError, match=unknown):
        CalibrationFile(calibration=header(), transmitters=(bad[0],),
                        extrinsic_covariance=_joint((1, 3), seed=5))  # fmt: skip
    with pytest.raises(ValidationError, match="a covariance needs 12 rows of 12"):
        JointCovariance(transmitters=(1, 2), matrix=np.eye(6).tolist())


def test_a_joint_covariance_with_the_intrinsics(tmp_path: Path) -> None:
    """Ten parameters per transmitter: sized so, its intrinsic blocks the roots of the
    transmitters' intrinsic 1-sigmas, and loaded as the service's ten per transmitter."""
    B = np.random.default_rng(7).normal(size=(20, 4))
    scale = np.tile([1e-5, 1e-5, 1e-5, 0.01, 0.01, 0.01, 1e-5, 1e-5, 1e-5, 0.01], 2)
    matrix = (B @ B.T + 0.1 * np.eye(20)) * np.outer(scale, scale)
    joint = JointCovariance(transmitters=(1, 2), parameters="extrinsics+intrinsics",
                            matrix=matrix.tolist())  # fmt: skip
    cal = []
    for tid in (1, 2):
        block = joint.block(tid)
        assert block.shape == (10, 10)
        rotation, translation = _roots(block[:6, :6])
        std = np.sqrt(np.diag(block[6:, 6:]))
        cal.append(calibrated(tid, seed=tid, rotation_std_deg=rotation,
                              translation_std_mm=translation,
                              normal_std_deg=np.degrees(std[:3]).tolist(),
                              delta_d_std_mm=float(std[3])))  # fmt: skip
    path = calibrated_config(tmp_path, cal)
    write_calibration(tmp_path / "cal" / "cal.toml", header(), cal, joint)
    assert read_calibration(tmp_path / "cal" / "cal.toml").extrinsic_covariance == joint
    array = load_config(path).transmitter_array()
    assert array.calibration_parameters == 10
    assert array.calibration_factor is not None
    np.testing.assert_allclose(array.calibration_factor @ array.calibration_factor.T, matrix,
                               rtol=1e-9, atol=1e-20)  # fmt: skip
    with pytest.raises(ValidationError, match="a covariance needs 20 rows of 20"):
        JointCovariance(transmitters=(1, 2), parameters="extrinsics+intrinsics",
                        matrix=matrix[:12, :12].tolist())  # fmt: skip
    wrong = [cal[0], calibrated(2, seed=2, rotation_std_deg=_roots(joint.block(2)[:6, :6])[0],
                                translation_std_mm=_roots(joint.block(2)[:6, :6])[1],
                                delta_d_std_mm=0.5)]  # fmt: skip
    with pytest.raises(ValidationError, match=r"transmitters\.1\.delta_d_std_mm"):
        CalibrationFile(calibration=header(), transmitters=tuple(wrong), extrinsic_covariance=joint)


def test_a_joint_covariance_in_both_places(tmp_path: Path) -> None:
    cal = [calibrated(t, seed=t, rotation_std_deg=None, translation_std_mm=None) for t in (1, 2)]
    path = calibrated_config(tmp_path, cal)
    joint = _joint((1, 2), seed=6)
    write_calibration(tmp_path / "cal" / "cal.toml", header(), cal, joint)
    text = path.read_text(encoding="utf-8")
    table = toml_table("[extrinsic_covariance]", joint.model_dump())
    path.write_text(text + "\n" + table, encoding="utf-8")
    with pytest.raises(ConfigFileError) as caught:
        load_config(path)
    [(key, message)] = caught.value.problems
    assert key == "extrinsic_covariance"
    assert "given here and in the calibration file" in message
