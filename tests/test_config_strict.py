"""Types as the contract means them: a file's value of the wrong type is an error
(no lax coercion of ``"1883"`` or ``1883.0``), environment text is parsed, a list
variable takes a JSON array only, and a name the configuration accepts can be
published (service contract section 1, "wrong type"; section 2)."""

from __future__ import annotations

import json
from operator import attrgetter
from pathlib import Path

import pytest

from tests.test_config import (
    Edit,
    append,
    assert_refused,
    base_text,
    problems_of,
    replace,
    write_config,
)
from wmps_acq.cli import main
from wmps_acq.config import load_config
from wmps_acq.payloads import PointPayload

FIRST_RECEIVER = "{ processor = 1, channel = 1, position_mm = [0.0000, 0.0000, 0.0000] }"
UDP = 'kind = "udp"\nbind = "0.0.0.0:5005"'
SERIAL = 'kind = "serial"\nport = "/dev/ttyUSB0"'


def first_receiver(text: str) -> Edit:
    return replace(FIRST_RECEIVER, "{ " + text + " }")


WRONG_TYPES: list[tuple[str, Edit, str, str]] = [
    ("port as a string", append('[mqtt]\nport = "1883"'), "mqtt.port",
     "expected an integer, got the string '1883'"),
    ("port as a float", append("[mqtt]\nport = 1883.0"), "mqtt.port",
     "expected an integer, got 1883.0"),
    ("qos as a string", append('[mqtt]\nqos = "1"'), "mqtt.qos",
     "expected an integer, got the string '1'"),
    ("qos true", append("[mqtt]\nqos = true"), "mqtt.qos", "expected an integer, got true"),
    ("qos as a float", append("[mqtt]\nqos = 1.0"), "mqtt.qos", "expected an integer, got 1.0"),
    ("tls as a string", append('[mqtt]\ntls = "false"'), "mqtt.tls",
     "expected true or false, got the string 'false'"),
    ("transmitter id as a string", replace("id = 1", 'id = "1"'), "transmitters[0].id",
     "expected an integer, got the string '1'"),
    ("delta_d as a string", replace("delta_d_mm = 2.1509", 'delta_d_mm = "2.1509"'),
     "transmitters[0].delta_d_mm", "expected a number, got the string '2.1509'"),
    ("speed as a string", replace("delta_d_mm = 1.1920", 'delta_d_mm = 1.1920\nspeed_rpm = "2100"'),
     "transmitters[1].speed_rpm", "expected a number, got the string '2100'"),
    ("rotation element as a string", replace("[[0.9999, 0.0069,", '[["0.9999", 0.0069,'),
     "transmitters[1].rotation[0][0]", "expected a number, got the string '0.9999'"),
    ("receiver channel as a string",
     first_receiver('processor = 1, channel = "1", position_mm = [0, 0, 0]'),
     "objects[0].receivers[0].channel", "expected an integer, got the string '1'"),
    ("receiver processor as a float",
     first_receiver("processor = 1.0, channel = 1, position_mm = [0, 0, 0]"),
     "objects[0].receivers[0].processor", "expected an integer, got 1.0"),
    ("receiver position as strings",
     first_receiver('processor = 1, channel = 1, position_mm = [0, "0", 0]'),
     "objects[0].receivers[0].position_mm[1]", "expected a number, got the string '0'"),
    ("point channel as a string", append('[[points]]\nname = "p"\nprocessor = 2\nchannel = "9"'),
     "points[0].channel", "expected an integer, got the string '9'"),
    ("flag as a string", append('[tracking]\nenabled = "false"'), "tracking.enabled",
     "expected true or false, got the string 'false'"),
    ("robust no", append('[solver]\nrobust = "no"'), "solver.robust",
     "expected true or false, got the string 'no'"),
    ("workers as a float", append("[solver]\nworkers = 2.0"), "solver.workers",
     "expected an integer, got 2.0"),
    ("jitter as a string", append('[solver]\nperiod_jitter_ppm = "2"'), "solver.period_jitter_ppm",
     'expected a number >= 0 or "auto", got the string \'2\''),
    ("deadline as a string", append('[assembler]\ndeadline_ms = "50"'), "assembler.deadline_ms",
     "expected a number, got the string '50'"),
    ("baudrate as a float", replace(UDP, SERIAL + "\nbaudrate = 921600.0"),
     "inputs[0].baudrate", "expected an integer, got 921600.0"),
    ("receive buffer as a string", replace(UDP, UDP + '\nrcvbuf_bytes = "1"'),
     "inputs[0].rcvbuf_bytes", "expected an integer, got the string '1'"),
    ("processor id as a string", append('[[processors]]\nid = "1"'), "processors[0].id",
     "expected an integer, got the string '1'"),
    ("tick rate as a string", append('[[processors]]\nid = 1\ntick_hz = "100000000"'),
     "processors[0].tick_hz", "expected a number, got the string '100000000'"),
    ("tick rate true", append("[[processors]]\nid = 1\ntick_hz = true"),
     "processors[0].tick_hz", "expected a number, got true"),
]  # fmt: skip


@pytest.mark.parametrize(
    ("what", "edit", "key", "fragment"), WRONG_TYPES, ids=[w[0] for w in WRONG_TYPES]
)
def test_a_wrong_type_in_the_file_is_an_error(
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    what: str,
    edit: Edit,
    key: str,
    fragment: str,
) -> None:
    assert_refused(write_config(tmp_path, edit(base_text())), key, fragment, capsys)


def test_an_integer_is_a_number(tmp_path: Path) -> None:
    """TOML's 2 where a float is expected is no wrong type: only the reverse is."""
    text = base_text()
    for edit in (
        replace("delta_d_mm = 2.1509", "delta_d_mm = 2\nspeed_rpm = 1800"),
        replace(FIRST_RECEIVER, "{ processor = 1, channel = 1, position_mm = [0, 0, 0] }"),
        replace("translation_mm = [-42.1087, -33.7295, 7.6584]", "translation_mm = [-42, -33, 7]"),
        append("[[processors]]\nid = 1\ntick_hz = 100000000"),
        append("[solver]\nperiod_jitter_ppm = 2\nsigma_theta_arcsec = 3"),
        append("[assembler]\ndeadline_ms = 50"),
    ):
        text = edit(text)
    config = load_config(write_config(tmp_path, text))
    values = [
        config.transmitters[0].delta_d_mm,
        config.transmitters[0].speed_rpm,
        config.objects[0].receivers[0].position_mm[0],
        config.transmitters[1].translation_mm[0],  # type: ignore[index]
        config.processors[0].tick_hz,
        config.solver.period_jitter_ppm,
        config.solver.sigma_theta_arcsec,
        config.assembler.deadline_ms,
    ]
    assert values == [2.0, 1800.0, 0.0, -42.0, 1e8, 2.0, 3.0, 50.0]
    assert all(type(v) is float for v in values)


ENV_TEXT = [
    ("WMPS_MQTT__PORT", "1885", "mqtt.port", 1885),
    ("WMPS_MQTT__QOS", "1", "mqtt.qos", 1),
    ("WMPS_MQTT__HOST", "broker.plant.local", "mqtt.host", "broker.plant.local"),
    ("WMPS_TRACKING__ENABLED", "false", "tracking.enabled", False),
    ("WMPS_SOLVER__ROBUST", "no", "solver.robust", False),
    ("WMPS_SOLVER__PERIOD_JITTER_PPM", "2", "solver.period_jitter_ppm", 2.0),
    ("WMPS_ASSEMBLER__DEADLINE_MS", "20", "assembler.deadline_ms", 20.0),
]


@pytest.mark.parametrize(("name", "text", "key", "expected"), ENV_TEXT)
def test_environment_text_is_parsed_as_the_keys_type(
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    name: str,
    text: str,
    key: str,
    expected: object,
) -> None:
    file = "[mqtt]\nport = 1884\nqos = 0\n[tracking]\nenabled = true\n[solver]\nrobust = true"
    monkeypatch.setenv(name, text)
    value = attrgetter(key)(load_config(write_config(tmp_path, append(file)(base_text()))))
    assert value == expected
    assert type(value) is type(expected)  # a plain str, int, ...: the marker does not leak


@pytest.mark.parametrize(
    ("name", "value", "key", "message"),
    [
        (
            "WMPS_INPUTS",
            '[{"kind": "serial", "port": "/dev/ttyUSB1", "baudrate": "115200"}]',
            "inputs[0].baudrate",
            "expected an integer, got the string '115200'",
        ),
        ("WMPS_MQTT", '{"qos": "1"}', "mqtt.qos", "expected an integer, got the string '1'"),
        ("WMPS_MQTT", '{"tls": 1}', "mqtt.tls", "expected true or false, got 1"),
    ],
)
def test_a_json_value_keeps_json_types(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, name: str, value: str, key: str, message: str
) -> None:
    """Only a variable's own text is parsed: inside JSON a quoted number is a string."""
    monkeypatch.setenv(name, value)
    path = write_config(tmp_path, base_text())
    assert problems_of(path) == [(f"{key} (from environment variable {name})", message)]


NOT_ARRAYS = [
    ("WMPS_TRANSMITTERS", '{"a": 1}', "a JSON object {...}"),
    ("WMPS_INPUTS", '{"kind": "udp", "bind": "1.2.3.4:9"}', "a JSON object {...}"),
    ("WMPS_OBJECTS", "null", "null"),
    ("WMPS_POINTS", '"probe1"', "the JSON string 'probe1'"),
    ("WMPS_PROCESSORS", "1", "1"),
]


@pytest.mark.parametrize(("name", "value", "got"), NOT_ARRAYS)
def test_a_list_variable_that_is_no_json_array_is_an_error(
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
    name: str,
    value: str,
    got: str,
) -> None:
    """Not silently ignored in favour of the file's list: a typo never passes."""
    monkeypatch.setenv(name, value)
    path = write_config(tmp_path, base_text())
    key = name.removeprefix("WMPS_").lower()
    assert problems_of(path) == [
        (key, f"{name}: expected a list, as a JSON array [...], got {got}")
    ]
    assert main(["check-config", str(path)]) == 2
    err = capsys.readouterr().err
    assert f"{path}: {key}: {name}: expected a list, as a JSON array" in err
    assert "Traceback" not in err


@pytest.mark.parametrize("name", ["WMPS_MQTT", "WMPS_SOLVER", "WMPS_ASSEMBLER", "WMPS_TRACKING"])
def test_a_table_variable_set_to_null_is_an_error(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, name: str
) -> None:
    """JSON null would otherwise set nothing (pydantic-settings drops it) and pass."""
    monkeypatch.setenv(name, "null")
    path = write_config(tmp_path, base_text())
    key = name.removeprefix("WMPS_").lower()
    assert problems_of(path) == [
        (key, f"{name}: expected a table, as a JSON object {{...}}, got null")
    ]


def test_a_refused_list_variable_is_not_blamed_for_the_files_list(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("WMPS_TRANSMITTERS", json.dumps({"id": 1}))
    edit = replace("n2 = [-0.7068, 0.0003, -0.7074]", "n2 = [-0.7068, 0.0003]")
    keys = [k for k, _ in problems_of(write_config(tmp_path, edit(base_text())))]
    assert sorted(keys) == ["transmitters", "transmitters[1].n2"]


def long_names(length: int) -> Edit:
    def edit(text: str) -> str:
        text = replace('name = "target"', f'name = "{"o" * length}"')(text)
        return append(f'[[points]]\nname = "{"p" * length}"\nprocessor = 2\nchannel = 1')(text)

    return edit


def test_a_name_of_128_characters_is_accepted_and_publishable(tmp_path: Path) -> None:
    config = load_config(write_config(tmp_path, long_names(128)(base_text())))
    name = config.points[0].name
    assert (len(config.objects[0].name), len(name)) == (128, 128)
    point = PointPayload(
        name=name, run_id="r", seq=0, t=0.0, position_mm=(0, 0, 0), std_mm=(0, 0, 0), n_planes=4
    )
    assert point.name == name


@pytest.mark.parametrize("key", ["objects[0].name", "points[0].name"])
def test_a_name_longer_than_a_payload_takes_is_an_error(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], key: str
) -> None:
    path = write_config(tmp_path, long_names(129)(base_text()))
    assert_refused(path, key, "at most 128 characters", capsys)
