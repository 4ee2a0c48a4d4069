"""``WMPS_`` environment overrides: they win over the file, lists come whole as JSON,
problems name the variable, and check-config applies them as run does."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from tests.test_config import append, base_text, write_config
from wmps_acq.cli import main
from wmps_acq.config import ConfigFileError, SerialInputConfig, load_config


@pytest.fixture
def config_path(tmp_path: Path) -> Path:
    text = append('[mqtt]\nhost = "10.0.0.1"\nport = 1884\n\n[solver]\nrobust = true')(base_text())
    return write_config(tmp_path, text)


def problems_of(path: Path) -> list[tuple[str, str]]:
    with pytest.raises(ConfigFileError) as caught:
        load_config(path)
    return caught.value.problems


def test_environment_wins_over_the_file_key_by_key(
    config_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("WMPS_MQTT__HOST", "broker.plant.local")
    monkeypatch.setenv("WMPS_SOLVER__ROBUST", "false")
    monkeypatch.setenv("WMPS_ASSEMBLER__DEADLINE_MS", "20")
    config = load_config(config_path)
    assert config.mqtt.host == "broker.plant.local"
    assert config.mqtt.port == 1884  # the file's, untouched by the override of host
    assert config.solver.robust is False
    assert config.assembler.deadline_ms == 20.0


def test_a_list_is_set_whole_as_json(config_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    inputs = [{"kind": "serial", "port": "/dev/ttyUSB1", "baudrate": 115200}]
    monkeypatch.setenv("WMPS_INPUTS", json.dumps(inputs))
    config = load_config(config_path)
    assert config.inputs == (
        SerialInputConfig(kind="serial", port="/dev/ttyUSB1", baudrate=115200),
    )


def test_a_table_can_be_set_whole_as_json(
    config_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("WMPS_MQTT", '{"topic_prefix": "cell7/wmps"}')
    config = load_config(config_path)
    assert config.mqtt.topic_prefix == "cell7/wmps"
    assert config.mqtt.host == "10.0.0.1"  # merged with the file's [mqtt]


@pytest.mark.parametrize(
    ("name", "value", "key", "fragment"),
    [
        ("WMPS_MQTT__PORT", "abc", "mqtt.port", "expected an integer, got 'abc'"),
        ("WMPS_MQTT__QOS", "2", "mqtt.qos", "expected a number <= 1, got '2'"),
        ("WMPS_MQTT__HOTS", "x", "mqtt.hots", "unknown key"),
        ("WMPS_COLOUR", "blue", "colour", "unknown key"),
        ("WMPS_INPUTS", '[{"kind": "udp", ', "inputs", "not valid JSON"),
        ("WMPS_INPUTS__0__BIND", "1.2.3.4:9", "inputs", "a list is set whole, as JSON"),
        (
            "WMPS_TRANSMITTERS",
            json.dumps(
                [
                    {
                        "id": 1,
                        "n1": [0, 1, 1],
                        "n2": [1, 0],
                        "delta_d_mm": 1.0,
                        "rotation": [[1, 0, 0], [0, 1, 0], [0, 0, 1]],
                        "translation_mm": [0, 0, 0],
                    }
                ]
            ),
            "transmitters[0].n2",
            "expected 3 numbers, got 2",
        ),
    ],
)
def test_a_bad_environment_value_names_the_variable(
    config_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
    name: str,
    value: str,
    key: str,
    fragment: str,
) -> None:
    monkeypatch.setenv(name, value)
    problems = problems_of(config_path)
    assert any(k.startswith(key) and name in k + m and fragment in m for k, m in problems), problems
    assert main(["check-config", str(config_path)]) == 2
    err = capsys.readouterr().err
    assert name in err
    assert "Traceback" not in err


def test_file_problems_are_not_blamed_on_the_environment(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("WMPS_MQTT__HOST", "broker")
    path = write_config(tmp_path, append("[mqtt]\nport = 0")(base_text()))
    assert [k for k, _ in problems_of(path)] == ["mqtt.port"]


def test_check_config_applies_the_environment(
    config_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setenv("WMPS_MQTT__HOST", "broker.plant.local")
    assert main(["check-config", str(config_path)]) == 0
    out = capsys.readouterr().out
    assert "mqtt: broker.plant.local:1884" in out
    assert "from the environment: WMPS_MQTT__HOST" in out


def test_a_file_named_from_the_environment_names_the_variable_when_missing(
    config_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("WMPS_CALIBRATION", "cal-2026-12.toml")
    monkeypatch.setenv("WMPS_MQTT__TLS", "true")
    monkeypatch.setenv("WMPS_MQTT__CA_FILE", "no-such-ca.pem")
    problems = problems_of(config_path)
    keys = [k for k, _ in problems]
    assert "calibration (from environment variable WMPS_CALIBRATION)" in keys, problems
    # one problem per missing file: not found, not also "not a usable CA certificate file"
    ca = [(k, m) for k, m in problems if k.startswith("mqtt.ca_file")]
    assert ca == [
        (
            "mqtt.ca_file (from environment variable WMPS_MQTT__CA_FILE)",
            f"file not found: {config_path.parent / 'no-such-ca.pem'}",
        )
    ], problems


def test_an_unusable_tls_file_from_the_environment_names_the_variable(
    config_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    (config_path.parent / "ca.pem").write_text("not a certificate\n", encoding="utf-8")
    monkeypatch.setenv("WMPS_MQTT", '{"tls": true, "ca_file": "ca.pem"}')
    problems = problems_of(config_path)
    assert [k for k, _ in problems] == ["mqtt.ca_file (from environment variable WMPS_MQTT)"]
    assert "not a usable CA certificate file" in problems[0][1]
