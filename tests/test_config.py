"""Configuration: every bad file of the service contract, defaults, geometry on load.

Each bad configuration is the seed paper's valid setup with one edit; the test
asserts the key path and the problem through `load_config` and through the
CLI (`check-config` exits 2, no traceback).
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from pydantic import ValidationError
from scipy.spatial.transform import Rotation as ScipyRotation

from tests.pki import make_pki
from tests.seed_setup import SETUP_PATH
from wmps_acq.cli import main
from wmps_acq.config import (
    DEFAULT_TICK_HZ,
    ConfigFileError,
    MqttConfig,
    SerialInputConfig,
    ServiceConfig,
    UdpInputConfig,
    load_config,
    load_setup,
)
from wmps_acq.errors import ConfigError
from wmps_acq.geometry import Transmitter

REPO = Path(__file__).resolve().parents[1]
INPUTS = '[[inputs]]\nkind = "udp"\nbind = "0.0.0.0:5005"\n\n'
Edit = Callable[[str], str]


def base_text() -> str:
    """The contract's claim: liu2013-setup.toml's blocks plus an input are a valid config."""
    return INPUTS + SETUP_PATH.read_text(encoding="utf-8")


def write_config(directory: Path, text: str, name: str = "wmps.toml") -> Path:
    path = directory / name
    path.write_text(text, encoding="utf-8")
    return path


def replace(old: str, new: str) -> Edit:
    def edit(text: str) -> str:
        assert old in text, f"test edit does not apply: {old!r}"
        return text.replace(old, new, 1)

    return edit


def append(block: str) -> Edit:
    return lambda text: text + "\n" + block + "\n"


def prepend(line: str) -> Edit:
    return lambda text: line + "\n" + text


def problems_of(path: Path) -> list[tuple[str, str]]:
    with pytest.raises(ConfigFileError) as caught:
        load_config(path)
    return caught.value.problems


TX2_ROTATION = (
    "rotation = [[0.9999, 0.0069, -0.0047], [-0.0069, 0.9999, -0.0037], [0.0047, 0.0037, 0.9999]]"
)
SECOND_OBJECT = """[[objects]]
name = "{name}"
receivers = [
{receivers}
]"""


def second_object(positions: list[str], name: str = "tool") -> Edit:
    rows = ",\n".join(
        f"  {{ processor = 2, channel = {k + 1}, position_mm = [{p}] }}"
        for k, p in enumerate(positions)
    )
    return append(SECOND_OBJECT.format(name=name, receivers=rows))


BAD: list[tuple[str, Edit, str, str]] = [
    ("unknown top-level key", prepend("colour = 1"), "colour", "unknown key"),
    ("negative period jitter", append("[solver]\nperiod_jitter_ppm = -1"),
     "solver.period_jitter_ppm", 'expected a number >= 0 or "auto", got -1'),
    ("period jitter neither a number nor auto", append('[solver]\nperiod_jitter_ppm = "ato"'),
     "solver.period_jitter_ppm", 'expected a number >= 0 or "auto", got the string \'ato\''),
    ("unknown nested key", append('[mqtt]\nhots = "x"'), "mqtt.hots", "unknown key"),
    ("top-level key below a table", append('[mqtt]\ncalibration = "cal.toml"'),
     "mqtt.calibration", "it is a top-level key: put it above the first [table] header"),
    ("allowed source that is a host name",
     replace('bind = "0.0.0.0:5005"', 'bind = "0.0.0.0:5005"\nallow_sources = ["proc1.local"]'),
     "inputs[0].allow_sources[0]", "got 'proc1.local' (host names are not resolved)"),
    (
        "unknown transmitter key",
        replace("delta_d_mm = 1.1920", "delta_d_mm = 1.1920\nn3 = [1.0, 0.0, 0.0]"),
        "transmitters[1].n3",
        "unknown key",
    ),
    (
        "wrong type",
        replace("delta_d_mm = 1.1920", 'delta_d_mm = "1.19 mm"'),
        "transmitters[1].delta_d_mm",
        "expected a number, got the string '1.19 mm'",
    ),
    ("wrong type of port", append('[mqtt]\nport = "a"'), "mqtt.port", "expected an integer"),
    ("true as a port", append("[mqtt]\nport = true"), "mqtt.port", "an integer, got true"),
    ("number as a flag", append("[tracking]\nenabled = 1"), "tracking.enabled", "true or false"),
    (
        "true in a vector",
        replace("n1 = [0.0, 0.6826, 0.7308]", "n1 = [0.0, true, 0.7308]"),
        "transmitters[0].n1[1]",
        "expected a number",
    ),
    (
        "vector length",
        replace("n2 = [-0.7068, 0.0003, -0.7074]", "n2 = [-0.7068, 0.0003]"),
        "transmitters[1].n2",
        "expected 3 numbers, got 2",
    ),
    (
        "rotation with two rows",
        replace(TX2_ROTATION, "rotation = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]"),
        "transmitters[1].rotation",
        "expected 3 rows, got 2",
    ),
    (
        "rotation with det < 0",
        replace("[0.0047, 0.0037, 0.9999]]", "[-0.0047, -0.0037, -0.9999]]"),
        "transmitters[1].rotation",
        "positive determinant",
    ),
    (
        "rotation that is no rotation (typo 0.0069 -> 0.0669)",
        replace("[[0.9999, 0.0069,", "[[0.9999, 0.0669,"),
        "transmitters[1].rotation",
        "not a rotation",
    ),
    (
        "normal near the spin axis",
        replace("n1 = [0.0, 0.6826, 0.7308]", "n1 = [0.0, 0.0009, 1.0]"),
        "transmitters[0].n1",
        "spin axis",
    ),
    (
        "zero normal",
        replace("n1 = [0.0, 0.6826, 0.7308]", "n1 = [0.0, 0.0, 0.0]"),
        "transmitters[0].n1",
        "non-zero",
    ),
    (
        "duplicate transmitter id",
        replace("id = 2", "id = 1"),
        "transmitters[1].id",
        "duplicate transmitter id 1",
    ),
    (
        "missing rotation without calibration",
        replace(TX2_ROTATION, ""),
        "transmitters[1].rotation",
        "missing",
    ),
    (
        "negative speed",
        replace("delta_d_mm = 1.1920", "delta_d_mm = 1.1920\nspeed_rpm = -5"),
        "transmitters[1].speed_rpm",
        "expected a number > 0, got -5",
    ),
    (
        "duplicate object name",
        second_object(["0, 0, 0", "100, 0, 0", "0, 100, 0"], name="target"),
        "objects[1].name",
        "duplicate name 'target'",
    ),
    (
        "point named like an object",
        append('[[points]]\nname = "target"\nprocessor = 3\nchannel = 1'),
        "points[0].name",
        "duplicate name 'target'",
    ),
    (
        "receiver of an object used by a point",
        append('[[points]]\nname = "probe"\nprocessor = 1\nchannel = 3'),
        "points[0]",
        "receiver 1:3 already used at objects[0].receivers[2]",
    ),
    (
        "receiver used twice in one object",
        replace("channel = 2,", "channel = 1,"),
        "objects[0].receivers[1]",
        "receiver 1:1 already used at objects[0].receivers[0]",
    ),
    (
        "name outside [A-Za-z0-9_-]",
        replace('name = "target"', 'name = "tar get"'),
        "objects[0].name",
        "expected text matching ^[A-Za-z0-9_-]+$, got 'tar get'",
    ),
    ("topic prefix with +", append('[mqtt]\ntopic_prefix = "wmps/+"'), "mqtt.topic_prefix", "+"),
    ("topic prefix with #", append('[mqtt]\ntopic_prefix = "a/#"'), "mqtt.topic_prefix", "#"),
    ("topic prefix leading /", append('[mqtt]\ntopic_prefix = "/wmps"'), "mqtt.topic_prefix", "/"),
    ("topic prefix trailing /", append('[mqtt]\ntopic_prefix = "wmps/"'), "mqtt.topic_prefix", "/"),
    ("empty topic prefix", append('[mqtt]\ntopic_prefix = ""'), "mqtt.topic_prefix", "empty"),
    ("empty topic level", append('[mqtt]\ntopic_prefix = "a//b"'), "mqtt.topic_prefix", "empty"),
    ("qos 2", append("[mqtt]\nqos = 2"), "mqtt.qos", "expected a number <= 1, got 2"),
    ("broker port 0", append("[mqtt]\nport = 0"), "mqtt.port", "expected a number >= 1, got 0"),
    ("broker port 70000", append("[mqtt]\nport = 70000"), "mqtt.port",
     "expected a number <= 65535, got 70000"),
    (
        "health interval over the contract's 5 s",
        append("[mqtt]\nhealth_interval_s = 6"),
        "mqtt.health_interval_s",
        "expected a number <= 5.0, got 6",
    ),
    (
        "password without username",
        append('[mqtt]\npassword = "secret"'),
        "mqtt.password",
        "given without username",
    ),
    (
        "ca_file without tls",
        append('[mqtt]\nca_file = "wmps.toml"'),
        "mqtt.ca_file",
        "needs tls = true",
    ),
    ("bind without port", replace('"0.0.0.0:5005"', '"0.0.0.0"'), "inputs[0].bind", "host:port"),
    ("bind port out of range", replace(":5005", ":70000"), "inputs[0].bind", "0..65535"),
    ("bind bad host", replace('"0.0.0.0:5005"', '"no_such host:5005"'), "inputs[0].bind", "host"),
    ("bind bare IPv6", replace('"0.0.0.0:5005"', '"::1:5005"'), "inputs[0].bind", "brackets"),
    ("no input", replace(INPUTS, ""), "inputs", "required key missing"),
    ("the same input twice", prepend(INPUTS), "inputs", "inputs[1] binds 0.0.0.0:5005 like"),
    ("input without kind", replace('kind = "udp"\n', ""), "inputs[0]", "key 'kind' missing"),
    (
        "no transmitter",
        lambda t: t.replace("[[transmitters]]", "[[x]]"),
        "transmitters",
        "required key missing",
    ),
    (
        "empty transmitter list",
        lambda t: "transmitters = []\n" + t.replace("[[transmitters]]", "[[x]]"),
        "transmitters",
        "needs at least 1 entries, got 0",
    ),
    ("unknown input kind", replace('kind = "udp"', 'kind = "tcp"'),
     "inputs[0].kind", "unknown kind 'tcp': expected one of 'udp', 'serial'"),
    ("udp input without bind", replace('bind = "0.0.0.0:5005"', ""), "inputs[0].bind", "missing"),
    (
        "serial input without port",
        replace('kind = "udp"\nbind = "0.0.0.0:5005"', 'kind = "serial"'),
        "inputs[0].port",
        "missing",
    ),
    (
        "serial input with a udp key",
        replace('kind = "udp"', 'kind = "serial"\nport = "/dev/ttyUSB0"'),
        "inputs[0].bind",
        "unknown key",
    ),
    (
        "reconnect delays the wrong way round",
        append("[mqtt]\nreconnect_min_s = 40"),
        "mqtt.reconnect_min_s",
        "exceeds reconnect_max_s = 30 s",
    ),
    (
        "serial reconnect delays the wrong way round",
        replace(
            'kind = "udp"\nbind = "0.0.0.0:5005"',
            'kind = "serial"\nport = "COM3"\nreconnect_max_s = 0.1',
        ),
        "inputs[0].reconnect_min_s",
        "exceeds reconnect_max_s",
    ),
    (
        "duplicate processor",
        append("[[processors]]\nid = 1\n[[processors]]\nid = 1"),
        "processors",
        "duplicate processor id",
    ),
]


@pytest.mark.parametrize(("what", "edit", "key", "fragment"), BAD, ids=[b[0] for b in BAD])
def test_bad_configuration_names_key_and_problem(
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    what: str,
    edit: Edit,
    key: str,
    fragment: str,
) -> None:
    assert_refused(write_config(tmp_path, edit(base_text())), key, fragment, capsys)


def assert_refused(path: Path, key: str, fragment: str, capsys: pytest.CaptureFixture[str]) -> None:
    """`load_config` names `key` with a message containing `fragment`; check-config exits 2."""
    problems = problems_of(path)
    assert any(k == key and fragment in message for k, message in problems), problems
    assert main(["check-config", str(path)]) == 2
    err = capsys.readouterr().err
    assert f"{path}: {key}: " in err
    assert "Traceback" not in err


def test_base_configuration_is_valid_and_seed_blocks_stand_as_they_are(tmp_path: Path) -> None:
    config = load_config(write_config(tmp_path, base_text()))
    assert [t.id for t in config.transmitters] == [1, 2]
    assert [len(o.receivers) for o in config.objects] == [6]
    assert config.inputs == (UdpInputConfig(kind="udp", bind="0.0.0.0:5005"),)


def test_allowed_sources_that_validate_are_the_ones_the_udp_driver_takes(
    tmp_path: Path,
) -> None:
    """check-config and run agree: what the file passes, the transport is built from."""
    from wmps_acq.service.inputs import transport_for

    sources = '["10.0.0.21", "10.0.0.22:5005", "fd00::21", "[fd00::22]:5005"]'
    edit = replace('bind = "0.0.0.0:5005"', f'bind = "0.0.0.0:5005"\nallow_sources = {sources}')
    config = load_config(write_config(tmp_path, edit(base_text())))
    udp = transport_for(config.inputs[0])
    assert udp.name == "udp:0.0.0.0:5005"
    # each entry reached the driver's allow-list as what it names: an IP, or an IP and port
    assert (udp._allow_ips, udp._allow_pairs) == (  # type: ignore[attr-defined]
        {"10.0.0.21", "fd00::21"}, {("10.0.0.22", 5005), ("fd00::22", 5005)}
    )


def test_every_problem_is_reported_at_once_one_line_each(tmp_path: Path) -> None:
    text = base_text()
    for edit in (
        replace("id = 2", "id = 1"),
        replace("n2 = [-0.7068, 0.0003, -0.7074]", "n2 = [-0.7068, 0.0003]"),
        append("[mqtt]\nqos = 3"),
        append('[[points]]\nname = "p"\nprocessor = 1\nchannel = 3'),
    ):
        text = edit(text)
    path = write_config(tmp_path, text)
    with pytest.raises(ConfigError) as caught:
        load_config(path)
    lines = str(caught.value).splitlines()
    assert len(lines) == 4
    assert all(line.startswith(f"{path}: ") for line in lines)
    keys = sorted(k for k, _ in caught.value.problems)  # type: ignore[attr-defined]
    assert keys == ["mqtt.qos", "points[0]", "transmitters[1].id", "transmitters[1].n2"]


def test_check_config_says_every_problem_line_is_its_own(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Each line of several problems starts with the program's name (only the first did)."""
    text = append("[mqtt]\nqos = 3")(replace("id = 2", "id = 1")(base_text()))
    path = write_config(tmp_path, text)
    assert main(["check-config", str(path)]) == 2
    lines = capsys.readouterr().err.splitlines()
    assert len(lines) == 2
    assert all(line.startswith(f"wmps-acq: {path}: ") for line in lines)


def test_missing_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "absent.toml"
    assert problems_of(path) == [("", "file not found")]
    assert main(["check-config", str(path)]) == 2
    assert f"{path}: file not found" in capsys.readouterr().err


def test_toml_syntax_error_gives_line_and_column(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = write_config(tmp_path, base_text().replace('"0.0.0.0:5005"', "0.0.0.0:5005"))
    [(key, message)] = problems_of(path)
    assert key == ""
    assert "TOML syntax error" in message
    assert "at line 3, column" in message  # the bad value is on line 3
    assert main(["check-config", str(path)]) == 2
    assert "Traceback" not in capsys.readouterr().err


def test_check_config_prints_a_summary_and_exits_0(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = write_config(tmp_path, base_text())
    assert main(["check-config", str(path)]) == 0
    out = capsys.readouterr().out
    assert "valid" in out
    assert "udp 0.0.0.0:5005" in out
    assert "target (6 receivers)" in out
    assert "solver: auto, 1 worker process(es), period jitter as measured" in out
    assert "calibration uncertainty: none stated" in out
    stated = write_config(tmp_path, base_text() + "\n[solver]\nperiod_jitter_ppm = 2\n", "b.toml")
    assert main(["check-config", str(stated)]) == 0
    assert "period jitter 2 ppm" in capsys.readouterr().out
    text = replace("delta_d_mm = 1.1920", "delta_d_mm = 1.1920\ntranslation_std_mm = [0, 0, 0.02]")
    one = write_config(tmp_path, text(base_text()), "c.toml")
    assert main(["check-config", str(one)]) == 0
    out = capsys.readouterr().out
    assert "calibration uncertainty: stated for transmitter(s) 2; calibration_covariance " in out
    # a transmitter's own covariance alone states it too, and a forced paper method's
    # poses carry it as well
    covariance = str(np.diag([1e-10] * 3 + [1e-4] * 3).tolist())
    with_covariance = f"delta_d_mm = 1.1920\nextrinsic_covariance = {covariance}"
    text = replace("delta_d_mm = 1.1920", with_covariance)
    own = write_config(tmp_path, text(base_text()) + '\n[solver]\nmethod = "six_point"\n', "d.toml")
    assert main(["check-config", str(own)]) == 0
    out = capsys.readouterr().out
    assert "stated for transmitter(s) 2; calibration_covariance carried by every pose" in out
    # the intrinsics' uncertainty alone, in degrees and mm: radians in the model
    intrinsics = (
        "delta_d_mm = 1.1920\nnormal_std_deg = [0.001, 0.002, 0.003]\ndelta_d_std_mm = 0.005"
    )
    text = replace("delta_d_mm = 1.1920", intrinsics)
    path = write_config(tmp_path, text(base_text()), "e.toml")
    assert main(["check-config", str(path)]) == 0
    assert "stated for transmitter(s) 2, their intrinsics' for 2; " in capsys.readouterr().out
    array = load_config(path).transmitter_array()
    assert array.calibration_parameters == 10
    assert array.calibration_factor is not None
    parameters = array.calibration_factor @ array.calibration_factor.T
    std = np.sqrt(np.diag(parameters)).reshape(2, 10)
    np.testing.assert_allclose(std[1, 6:], [*np.radians([0.001, 0.002, 0.003]), 0.005])
    assert not std[1, :6].any()  # the extrinsics exact, as nothing says otherwise
    assert not std[0].any()  # transmitter 1 states nothing
    bad = write_config(tmp_path, replace("delta_d_std_mm = 0.005", "delta_d_std_mm = -1")(
        text(base_text())), "f.toml")  # fmt: skip
    assert main(["check-config", str(bad)]) == 2
    assert "transmitters[1].delta_d_std_mm" in capsys.readouterr().err


def test_check_config_into_a_pipe_nobody_reads_ends_without_a_traceback() -> None:
    """``wmps-acq check-config FILE | head -n 0``: the reader is gone before the summary is
    written; one exit status, nothing on stderr (it was a BrokenPipeError traceback)."""
    config = REPO / "deploy" / "liu2013.toml"
    command = [sys.executable, "-m", "wmps_acq.cli", "check-config", str(config)]
    read_end, write_end = os.pipe()
    os.close(read_end)
    try:
        done = subprocess.run(
            command,
            stdout=write_end, stderr=subprocess.PIPE, timeout=60, check=False,
        )
    finally:
        os.close(write_end)
    assert done.returncode == 1
    assert done.stderr == b""


def test_deploy_example_validates(capsys: pytest.CaptureFixture[str]) -> None:
    path = REPO / "deploy" / "liu2013.toml"
    config = load_config(path)
    assert [(t.id, t.speed_rpm) for t in config.transmitters] == [(1, 1800.0), (2, 2100.0)]
    assert config.inputs[0] == UdpInputConfig(kind="udp", bind="0.0.0.0:5005")
    assert main(["check-config", str(path)]) == 0
    capsys.readouterr()


def test_load_setup_reads_the_seed_file_alone() -> None:
    setup = load_setup(SETUP_PATH)
    models = setup.transmitter_models()
    assert [t.id for t in models] == [1, 2]
    assert setup.objects[0].receivers[2].position_mm == (164.0845, 373.3444, -79.714)


def test_load_setup_refuses_service_sections(tmp_path: Path) -> None:
    path = write_config(tmp_path, base_text())
    with pytest.raises(ConfigFileError) as caught:
        load_setup(path)
    assert ("inputs", "unknown key (a typo? every key is listed in docs/configuration.md)") in (
        caught.value.problems
    )


def test_normals_are_normalised_never_reoriented(tmp_path: Path) -> None:
    text = replace("n1 = [0.0, 0.6826, 0.7308]", "n1 = [0.0, -3.0, -4.0]")(base_text())
    config = load_config(write_config(tmp_path, text))
    assert config.transmitters[0].n1 == pytest.approx((0.0, -0.6, -0.8), abs=1e-15)


def test_printed_rotation_is_projected_onto_the_nearest_rotation(tmp_path: Path) -> None:
    config = load_config(write_config(tmp_path, base_text()))
    printed = np.array(
        [[0.9999, 0.0069, -0.0047], [-0.0069, 0.9999, -0.0037], [0.0047, 0.0037, 0.9999]]
    )
    R = np.array(config.transmitters[1].rotation)
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-14)
    assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-14)
    assert np.max(np.abs(R - printed)) < 1e-4  # printed to 4 decimals: the change is rounding


def test_exact_rotation_is_kept_bit_for_bit(tmp_path: Path) -> None:
    R = ScipyRotation.from_euler("xyz", [10.0, -20.0, 30.0], degrees=True).as_matrix()
    rows = ", ".join("[" + ", ".join(repr(float(x)) for x in row) + "]" for row in R)
    text = replace(TX2_ROTATION, f"rotation = [{rows}]")(base_text())
    config = load_config(write_config(tmp_path, text))
    assert config.transmitters[1].rotation == tuple(tuple(float(x) for x in row) for row in R)


def test_transmitter_models_match_the_geometry_model_built_directly(tmp_path: Path) -> None:
    text = replace("delta_d_mm = 1.1920", "delta_d_mm = 1.1920\nspeed_rpm = 2100")(base_text())
    [t1, t2] = load_config(write_config(tmp_path, text)).transmitter_models()
    direct = Transmitter(
        id=2,
        n1=np.array([0.0, 0.7423, 0.6701]),
        n2=np.array([-0.7068, 0.0003, -0.7074]),
        delta_d_mm=1.1920,
        R_tx2glob=np.array(
            [[0.9999, 0.0069, -0.0047], [-0.0069, 0.9999, -0.0037], [0.0047, 0.0037, 0.9999]]
        ),
        T_tx2glob_mm=np.array([-42.1087, -33.7295, 7.6584]),
        speed_rpm=2100.0,
    )
    np.testing.assert_allclose(t2.normals_tx, direct.normals_tx, atol=1e-15)
    np.testing.assert_allclose(t2.offsets_tx, direct.offsets_tx, atol=1e-15)
    np.testing.assert_allclose(t2.R_tx2glob, direct.R_tx2glob, atol=1e-15)
    np.testing.assert_array_equal(t2.T_tx2glob_mm, direct.T_tx2glob_mm)
    assert t2.omega_nominal_rad_s == pytest.approx(2 * np.pi * 35.0)
    assert np.isnan(t1.omega_nominal_rad_s)


def test_contract_defaults(tmp_path: Path) -> None:
    config = load_config(write_config(tmp_path, base_text()))
    mqtt = config.mqtt
    assert (mqtt.host, mqtt.port, mqtt.topic_prefix, mqtt.qos) == ("127.0.0.1", 1883, "wmps", 0)
    assert mqtt.health_interval_s <= 5.0
    assert config.solver.method == "auto"
    assert config.solver.period_jitter is None  # "auto": as the assembler measures it
    assert config.processors == ()
    serial = SerialInputConfig(kind="serial", port="/dev/ttyUSB0")
    assert serial.baudrate == 921600


def test_tick_rate_configured_else_announced_else_default(tmp_path: Path) -> None:
    text = append("[[processors]]\nid = 1\ntick_hz = 80000000\n[[processors]]\nid = 2")(base_text())
    config = load_config(write_config(tmp_path, text))
    assert config.tick_hz(1, announced_hz=100e6) == 80e6
    assert config.tick_hz(2, announced_hz=50e6) == 50e6
    assert config.tick_hz(3) == DEFAULT_TICK_HZ == 100e6


def test_client_id_is_stable_and_derived_from_the_prefix() -> None:
    a = MqttConfig(topic_prefix="plant/cell7")
    assert a.effective_client_id == MqttConfig(topic_prefix="plant/cell7").effective_client_id
    assert a.effective_client_id != MqttConfig(topic_prefix="plant/cell8").effective_client_id
    assert MqttConfig(client_id="me").effective_client_id == "me"
    # "/" becomes "-": prefixes that differ only there still get distinct ids
    dashed = {MqttConfig(topic_prefix=p).effective_client_id for p in ("x/a-b", "x-a/b", "x/a/b")}
    assert len(dashed) == 3


def test_udp_bind_parsing() -> None:
    assert UdpInputConfig(kind="udp", bind="[::]:5005").host_port == ("::", 5005)
    assert UdpInputConfig(kind="udp", bind="localhost:0").host_port == ("localhost", 0)


@pytest.fixture
def pki(tmp_path: Path) -> Path:
    if shutil.which("openssl") is None:
        pytest.skip("needs openssl")
    return make_pki(tmp_path / "pki", "broker.test")


@pytest.mark.parametrize(
    ("name", "why"),
    [("a" * 400, "File name too long"), ("~nosuchuser/ca.pem", "home directory")],
    ids=["too long", "unknown user"],
)
def test_an_unusable_file_name_is_a_problem_at_its_key(
    tmp_path: Path, name: str, why: str
) -> None:
    """A file name the system refuses (longer than NAME_MAX, ``~`` of a user that does not
    exist) raised OSError or RuntimeError out of the path check: a traceback where a
    configuration problem belongs, for the calibration file too."""
    text = f'calibration = "{name}"\n' + append(f'[mqtt]\ntls = true\nca_file = "{name}"')(
        base_text()
    )
    problems = dict(problems_of(write_config(tmp_path, text)))
    for key in ("mqtt.ca_file", "calibration"):
        assert problems[key].startswith("not a usable file name (")
        assert why in problems[key]


def test_tls_files_resolve_relative_to_the_config_file(tmp_path: Path, pki: Path) -> None:
    shutil.copy(pki / "ca.crt", tmp_path / "ca.pem")
    text = append(
        '[mqtt]\ntls = true\nca_file = "ca.pem"\ncertfile = "client.pem"\nkeyfile = "client.key"'
    )(base_text())
    problems = problems_of(write_config(tmp_path, text))
    assert ("mqtt.certfile", f"file not found: {tmp_path / 'client.pem'}") in problems
    (tmp_path / "client.pem").mkdir()
    problems = problems_of(write_config(tmp_path, text))
    assert ("mqtt.certfile", f"a directory, not a file: {tmp_path / 'client.pem'}") in problems
    (tmp_path / "client.pem").rmdir()
    shutil.copy(pki / "client.crt", tmp_path / "client.pem")
    shutil.copy(pki / "client.key", tmp_path / "client.key")
    config = load_config(write_config(tmp_path, text))
    assert config.mqtt.ca_file == str(tmp_path / "ca.pem")


@pytest.mark.parametrize(
    ("broken", "key", "fragment"),
    [
        ("ca_file", "mqtt.ca_file", "not a usable CA certificate file"),
        ("certfile", "mqtt.certfile / mqtt.keyfile", "not a usable certificate and key"),
        ("keyfile", "mqtt.certfile / mqtt.keyfile", "not a usable certificate and key"),
    ],
)
def test_tls_files_that_hold_no_certificate_are_the_files_problem(
    tmp_path: Path, pki: Path, capsys: pytest.CaptureFixture[str],
    broken: str, key: str, fragment: str,
) -> None:  # fmt: skip
    """check-config loads them as run will: no traceback at start (exit 2, the key)."""
    files = {
        "ca_file": pki / "ca.crt", "certfile": pki / "client.crt", "keyfile": pki / "client.key"
    }  # fmt: skip
    if broken == "keyfile":  # a key that is not the certificate's
        files["keyfile"] = pki / "server.key"
    else:
        files[broken] = tmp_path / "not-a-certificate.pem"
        files[broken].write_text("not a certificate\n", encoding="utf-8")
    lines = "\n".join(f'{name} = "{path}"' for name, path in files.items())
    path = write_config(tmp_path, append(f"[mqtt]\ntls = true\n{lines}")(base_text()))
    [(where, message)] = problems_of(path)
    assert where == key
    assert fragment in message
    assert main(["check-config", str(path)]) == 2
    err = capsys.readouterr().err
    assert key in err
    assert "Traceback" not in err


def test_programmatic_construction_gets_the_same_cross_checks(tmp_path: Path) -> None:
    config = load_config(write_config(tmp_path, base_text()))
    twin = config.transmitters[0]
    with pytest.raises(ValidationError, match="duplicate transmitter id 1"):
        ServiceConfig(inputs=config.inputs, transmitters=(twin, twin))


def test_docs_list_every_key() -> None:
    from wmps_acq import config as package

    docs = (REPO / "docs" / "configuration.md").read_text(encoding="utf-8")
    models = [
        getattr(package, name)
        for name in package.__all__
        if name.endswith(("Config", "Header", "Transmitter", "Covariance", "Response"))
        and name != "InputConfig"
    ]

    def documented(key: str) -> bool:
        return any(f"`{form}`" in docs for form in (key, f"[{key}]", f"[[{key}]]"))

    missing = [
        f"{m.__name__}.{key}" for m in models for key in m.model_fields if not documented(key)
    ]
    assert not missing


def test_contract_example_is_valid_with_a_warning_for_its_two_receiver_object(
    capsys: pytest.CaptureFixture[str],
) -> None:
    path = Path(__file__).parent / "data" / "contract-example.toml"
    assert main(["check-config", str(path)]) == 0
    out = capsys.readouterr().out
    assert "warning: objects[0] ('target'): 2 receiver(s)" in out


@pytest.mark.parametrize(
    ("positions", "fragment"),
    [
        (["0, 0, 0", "100, 0, 0"], "2 receiver(s): a rigid body needs at least 3"),
        (["0, 0, 0", "100, 0, 0", "200, 0.001, 0"], "one straight line"),
    ],
)
def test_an_object_that_can_never_have_a_pose_is_warned_about(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], positions: list[str], fragment: str
) -> None:
    path = write_config(tmp_path, second_object(positions)(base_text()))
    config = load_config(path)
    assert len(config.warnings()) == 1
    assert config.warnings()[0].startswith("objects[1] ('tool'): ")
    assert fragment in config.warnings()[0]
    assert main(["check-config", str(path)]) == 0
    assert fragment in capsys.readouterr().out


def test_a_receiver_on_a_processor_the_processors_table_does_not_list_is_warned_about(
    tmp_path: Path,
) -> None:
    """[[processors]] lists the cell's processors: a receiver on another (a mistyped id)
    would never be seen, silently; without the table nothing is said."""
    assert load_config(write_config(tmp_path, base_text())).warnings() == []
    listed = append("[[processors]]\nid = 2")(base_text())
    warnings = load_config(write_config(tmp_path, listed)).warnings()
    assert warnings
    assert all("processor 1 is not in [[processors]] (listed: [2])" in w for w in warnings)
    assert warnings[0].startswith("objects[0].receivers[0]: ")


def test_more_solver_workers_than_objects_is_warned_about(tmp_path: Path) -> None:
    config = load_config(write_config(tmp_path, base_text() + "\n[solver]\nworkers = 4\n"))
    names = len(config.objects) + len(config.points)
    assert names < 4
    assert config.warnings() == [
        f"solver.workers = 4, but {names} object(s) and point(s) to share: "
        f"{names} worker process(es) will run"
    ]
    few = load_config(write_config(tmp_path, base_text() + f"\n[solver]\nworkers = {names}\n"))
    assert few.warnings() == []
