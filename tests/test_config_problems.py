"""Bad configurations as the console script meets them: `check-config` and `run` end with
exit status 2, each problem on its line naming the file and the key path, no traceback
(service contract section 1), and `check-config` prints every problem at once.

Each case is a configuration that once passed one of the layers (or crashed in one): the
two commands are run as processes, as an operator runs them.
"""

from __future__ import annotations

import asyncio
import os
import socket
import subprocess
import sys
from pathlib import Path

import aiomqtt
import numpy as np
import pytest
from pydantic import BaseModel

from drivers.udp import parse_host_port
from tests.broker import MosquittoBroker
from tests.test_config import INPUTS, base_text, write_config
from tests.test_config_calibration import INTRINSICS, calibrated, header
from wmps_acq.config import (
    AssemblerConfig,
    MqttConfig,
    SerialInputConfig,
    SolverConfig,
    TrackingConfig,
    UdpInputConfig,
    write_calibration,
)
from wmps_acq.publish.topics import Topics

#: The longest a bad configuration may take to be refused (a run that starts is a failure).
REFUSAL_TIMEOUT_S = 30.0
COMMANDS = ("check-config", "run")


def wmps_acq(
    command: str, path: Path, env: dict[str, str] | None = None
) -> subprocess.CompletedProcess[str]:
    """`wmps-acq check-config PATH` or `wmps-acq run --config PATH` as a process, with the
    test's environment less any ``WMPS_`` variable, plus `env`."""
    clean = {k: v for k, v in os.environ.items() if not k.upper().startswith("WMPS_")}
    clean.update(env or {})
    args = [str(path)] if command == "check-config" else ["--config", str(path)]
    if command == "run":  # one that does start must not reach a broker another test runs
        clean.setdefault("WMPS_MQTT__PORT", "1")
    try:
        return subprocess.run(
            [sys.executable, "-m", "wmps_acq.cli", command, *args],
            capture_output=True, text=True, env=clean, timeout=REFUSAL_TIMEOUT_S, check=False,
        )  # fmt: skip
    except subprocess.TimeoutExpired as exc:
        pytest.fail(f"{command} did not refuse {path} within {REFUSAL_TIMEOUT_S} s: {exc}")


def refused(
    command: str, path: Path, env: dict[str, str] | None = None
) -> list[tuple[str, str]]:
    """(key path, message) of each line `command` prints for `path`, after asserting exit
    status 2, no traceback, every line naming the file."""
    done = wmps_acq(command, path, env)
    assert done.returncode == 2, (done.returncode, done.stderr)
    assert "Traceback" not in done.stderr, done.stderr
    lines = [line for line in done.stderr.splitlines() if line.startswith("wmps-acq: ")]
    assert lines, done.stderr
    prefix = f"wmps-acq: {path}: "
    assert all(line.startswith(prefix) for line in lines), lines
    return [tuple(line[len(prefix) :].split(": ", 1)) for line in lines]  # type: ignore[misc]


def said(problems: list[tuple[str, str]], key: str, fragment: str) -> bool:
    return any(k == key and fragment in message for k, message in problems)


# -- bug: a transmitter id that is an array or a table beside a calibration file ---------


@pytest.mark.parametrize("command", COMMANDS)
@pytest.mark.parametrize(
    ("value", "shown"), [("[1]", "a list [1]"), ("{ a = 1 }", "a table {'a': 1}")]
)
def test_an_id_that_is_a_list_or_table_beside_a_calibration_is_its_type_error(
    tmp_path: Path, command: str, value: str, shown: str
) -> None:
    """It crashed (unhashable type) while the calibration was matched by id, exit 1."""
    write_calibration(tmp_path / "cal.toml", header(), [calibrated(1, seed=1)])
    text = 'calibration = "cal.toml"\n' + INPUTS + INTRINSICS.split("[[transmitters]]\nid = 2")[0]
    path = write_config(tmp_path, text.replace("id = 1", f"id = {value}", 1))
    problems = refused(command, path)
    assert said(problems, "transmitters[0].id", f"expected an integer, got {shown}"), problems


def test_the_base_configuration_runs_past_loading(tmp_path: Path) -> None:
    """The harness itself: a valid file is not refused (check-config exits 0)."""
    done = wmps_acq("check-config", write_config(tmp_path, base_text()))
    assert done.returncode == 0, done.stderr


# -- bug: a receive buffer the socket option cannot take ---------------------------------


@pytest.mark.parametrize("command", COMMANDS)
def test_a_receive_buffer_beyond_a_c_int_is_refused(tmp_path: Path, command: str) -> None:
    """2^31 passed check-config; run then failed in setsockopt (TypeError, exit 1)."""
    text = base_text().replace('bind = "0.0.0.0:5005"', 'bind = "127.0.0.1:0"')
    path = write_config(tmp_path, text.replace(":0\"", ':0"\nrcvbuf_bytes = 2147483648', 1))
    problems = refused(command, path)
    assert said(
        problems, "inputs[0].rcvbuf_bytes", "expected a number <= 2147483647, got 2147483648"
    ), problems
    largest = write_config(tmp_path, text.replace(":0\"", ':0"\nrcvbuf_bytes = 2147483647', 1))
    assert wmps_acq("check-config", largest).returncode == 0


# -- bug: finite uncertainties whose variances are not ------------------------------------

ONE_TRANSMITTER = INPUTS.replace("0.0.0.0:5005", "127.0.0.1:0") + INTRINSICS.split(
    "[[transmitters]]\nid = 2"
)[0].replace(
    "speed_rpm = 1800",
    "rotation = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]\n"
    "translation_mm = [0.0, 0.0, 0.0]",
)
HUGE_SIGMAS = [
    ("translation_std_mm", "[1e160, 0.0, 0.0]", "mm", "[1e+160, 0.0, 0.0]"),
    ("rotation_std_deg", "[0.0, 1e160, 0.0]", "deg", "[0.0, 1e+160, 0.0]"),
    ("normal_std_deg", "[0.0, 0.0, 1e160]", "deg", "[0.0, 0.0, 1e+160]"),
    ("delta_d_std_mm", "1e200", "mm", "1e+200"),
]


def huge_covariance(off_diagonal: str = "1e308") -> str:
    """A 6x6 covariance of finite elements whose sum with its transpose is not finite."""
    rows = [["0.0"] * 6 for _ in range(6)]
    for k in range(6):
        rows[k][k] = "1.7e308"
    rows[4][5], rows[5][4] = off_diagonal, "1e308"
    return "[" + ", ".join("[" + ", ".join(row) + "]" for row in rows) + "]"


@pytest.mark.parametrize("command", COMMANDS)
@pytest.mark.parametrize(
    ("key", "value", "unit", "shown"), HUGE_SIGMAS, ids=[h[0] for h in HUGE_SIGMAS]
)
def test_a_1_sigma_whose_variance_overflows_is_refused_at_its_key(
    tmp_path: Path, command: str, key: str, value: str, unit: str, shown: str
) -> None:
    """1e160 mm squares to inf: check-config said "valid", then the transmitter model (in
    the summary, in run's pipeline) raised GeometryError with a traceback, exit 1."""
    path = write_config(tmp_path, ONE_TRANSMITTER + f"{key} = {value}\n")
    problems = refused(command, path)
    bound = "1.341e+154 mm" if unit == "mm" else "7.682e+155 deg"  # sqrt(max float) mm, rad
    message = (
        f"expected 1-sigmas below {bound} (squared, a variance over 1.798e+308 is not a "
        f"finite number), got {shown}"
    )
    assert problems == [(f"transmitters[0].{key}", message)], problems


@pytest.mark.parametrize("command", COMMANDS)
@pytest.mark.parametrize(("key", "value", "unit", "shown"), HUGE_SIGMAS[:2], ids=["T", "R"])
def test_a_1_sigma_whose_variance_overflows_in_the_calibration_file_names_it(
    tmp_path: Path, command: str, key: str, value: str, unit: str, shown: str
) -> None:
    cal = tmp_path / "cal.toml"
    write_calibration(cal, header(), [calibrated(1, seed=1)])
    lines = [
        line for line in cal.read_text(encoding="utf-8").splitlines()
        if not line.startswith(("rotation_std_deg", "translation_std_mm"))
    ]  # fmt: skip
    cal.write_text("\n".join(lines) + f"\n{key} = {value}\n", encoding="utf-8")
    text = 'calibration = "cal.toml"\n' + INPUTS + INTRINSICS.split("[[transmitters]]\nid = 2")[0]
    problems = refused(command, write_config(tmp_path, text))
    assert said(problems, "calibration", f"{cal}: transmitters[0].{key}: expected 1-sigmas below")
    assert said(problems, "calibration", f"got {shown}"), problems


def test_a_covariance_of_elements_near_the_largest_float_is_taken(tmp_path: Path) -> None:
    """Elements ~1e308 are finite and make a covariance: made symmetric as (m + m^T) / 2,
    its diagonal was inf (check-config "valid", then a GeometryError traceback)."""
    from wmps_acq.config import load_config

    for off_diagonal in ("1e308", "1.0000001e308"):  # symmetric, and to printed rounding
        text = ONE_TRANSMITTER + f"extrinsic_covariance = {huge_covariance(off_diagonal)}\n"
        path = write_config(tmp_path, text)
        done = wmps_acq("check-config", path)
        assert done.returncode == 0, done.stderr
        assert "calibration uncertainty: stated for transmitter(s) 1" in done.stdout
        array = load_config(path).transmitter_array()
        assert array.calibration_factor is not None
        assert np.all(np.isfinite(array.calibration_factor))
        [transmitter] = array.transmitters
        assert transmitter.extrinsic_covariance is not None
        assert np.all(np.isfinite(transmitter.extrinsic_covariance))
        assert transmitter.extrinsic_covariance[5, 4] == transmitter.extrinsic_covariance[4, 5]


@pytest.mark.parametrize("command", COMMANDS)
def test_an_intrinsic_response_that_makes_the_covariance_overflow_is_refused(
    tmp_path: Path, command: str
) -> None:
    """Each number finite, M S M^T is not: the square root of the poses' calibration
    covariance failed at start (LinAlgError traceback; check-config exited 0)."""
    row = "[" + ", ".join(["1e200"] * 4) + "]"
    text = ONE_TRANSMITTER + "normal_std_deg = [1.0, 1.0, 1.0]\n\n[intrinsic_response]\n"
    text += "transmitters = [1]\nmatrix = [" + ", ".join([row] * 6) + "]\n"
    problems = refused(command, write_config(tmp_path, text))
    assert said(problems, "intrinsic_response.matrix", "the calibration covariance the poses "
                "carry has elements beyond the largest float 1.798e+308"), problems  # fmt: skip


# -- bug: check-config printed only some of the problems ---------------------------------

COVARIANCE = "[" + ", ".join(
    "[" + ", ".join("1e-06" if i == j else "0.0" for j in range(6)) + "]" for i in range(6)
) + "]"  # fmt: skip
SERIAL = 'kind = "serial"\nport = "COM3"\n'
EVERY_PROBLEM: list[tuple[str, str, str, list[tuple[str, str]]]] = [
    ("qos and a password without username", "", '[mqtt]\nqos = 5\npassword = "secret"', [
        ("mqtt.qos", "expected a number <= 1, got 5"),
        ("mqtt.password", "given without username"),
    ]),
    ("an unusable CA file and a deadline", "",
     '[mqtt]\ntls = true\nca_file = "empty.pem"\n\n[assembler]\ndeadline_ms = 0', [
        ("assembler.deadline_ms", "expected a number > 0, got 0"),
        ("mqtt.ca_file", "not a usable CA certificate file"),
    ]),
    ("a serial baudrate and the reconnection delays", SERIAL + "baudrate = 1.5\n"
     "reconnect_max_s = 0.1\n", "", [
        ("inputs[0].baudrate", "expected an integer, got 1.5"),
        ("inputs[0].reconnect_min_s", "0.5 s exceeds reconnect_max_s = 0.1 s"),
    ]),
    ("the mqtt delays and a key", "", "[mqtt]\nreconnect_min_s = 40\nhots = 1\nkeyfile = 'k'", [
        ("mqtt.hots", "unknown key"),
        ("mqtt.keyfile", "needs tls = true"),
        ("mqtt.keyfile", "given without certfile"),
        ("mqtt.reconnect_min_s", "40 s exceeds reconnect_max_s = 30 s"),
    ]),
    ("a normal and 1-sigmas that are not the covariance's", "",
     f"translation_std_mm = [1.0, 1.0, 1.0]\nextrinsic_covariance = {COVARIANCE}\n"
     "n1 = [0.0, 0.6826]", [
        ("transmitters[0].n1", "expected 3 numbers, got 2"),
        ("transmitters[0].translation_std_mm", "are not the roots of extrinsic_covariance's"),
    ]),
    ("a joint table of a transmitter not configured, and qos", "",
     f"[mqtt]\nqos = 9\n\n[extrinsic_covariance]\ntransmitters = [7]\nmatrix = {COVARIANCE}", [
        ("mqtt.qos", "expected a number <= 1, got 9"),
        ("extrinsic_covariance.transmitters", "transmitter(s) [7] not in [[transmitters]]"),
    ]),
    ("a joint table of repeated ids and the wrong size", "",
     f"[extrinsic_covariance]\ntransmitters = [1, 1]\nmatrix = {COVARIANCE}", [
        ("extrinsic_covariance.transmitters", "duplicate transmitter id(s) [1]"),
        ("extrinsic_covariance.matrix", "a covariance needs 12 rows of 12, got shape (6, 6)"),
    ]),
]


@pytest.mark.parametrize("command", COMMANDS)
@pytest.mark.parametrize(
    ("what", "input_table", "appended", "expected"),
    EVERY_PROBLEM,
    ids=[e[0] for e in EVERY_PROBLEM],
)
def test_every_problem_is_printed_at_once(
    tmp_path: Path, command: str, what: str, input_table: str, appended: str,
    expected: list[tuple[str, str]],
) -> None:  # fmt: skip
    """A check across keys (a model's after validator, the TLS files) was skipped when any
    other key of its table (or of the file) was wrong: one problem shown, the next one
    only after it was fixed."""
    (tmp_path / "empty.pem").write_text("", encoding="utf-8")
    (tmp_path / "k").write_text("", encoding="utf-8")
    text = ONE_TRANSMITTER
    if input_table:
        text = text.replace('kind = "udp"\nbind = "127.0.0.1:0"\n', input_table)
    if appended.startswith(("translation_std_mm", "n1")):  # the transmitter's own keys
        keys = appended.splitlines()
        text = text.replace("n1 = [0.0, 0.6826, 0.7308]\n", "") + "\n".join(keys) + "\n"
    elif appended:
        text += "\n" + appended + "\n"
    problems = refused(command, write_config(tmp_path, text))
    assert len(problems) == len(expected), problems
    for key, fragment in expected:
        assert said(problems, key, fragment), (key, fragment, problems)


def test_a_calibration_file_has_every_problem_printed_at_once(tmp_path: Path) -> None:
    """Its transmitters' and joint table's checks across keys ran after validation too."""
    from wmps_acq.config import ConfigFileError, read_calibration

    cal = tmp_path / "cal.toml"
    write_calibration(cal, header(), [calibrated(1, seed=1)])
    text = cal.read_text(encoding="utf-8").replace("rms_residual_mm = 0.30000000000000004\n", "")
    lines = [line for line in text.splitlines() if not line.startswith("translation_std_mm")]
    lines += ["translation_std_mm = [1.0, 1.0, 1.0]", f"extrinsic_covariance = {COVARIANCE}"]
    lines += ["", "[extrinsic_covariance]", "transmitters = [1, 1]", f"matrix = {COVARIANCE}"]
    cal.write_text("\n".join(lines) + "\n", encoding="utf-8")
    with pytest.raises(ConfigFileError) as caught:
        read_calibration(cal)
    keys = sorted(key for key, _ in caught.value.problems)
    assert keys == [
        "calibration.rms_residual_mm",  # required key missing
        "extrinsic_covariance.matrix",  # 6 x 6 for two ids
        "extrinsic_covariance.transmitters",  # repeated (so not compared with the others)
        "transmitters[0].rotation_std_deg",  # not the roots of its covariance's diagonal
        "transmitters[0].translation_std_mm",  # likewise
    ], caught.value.problems


# -- bug: a variable below a key that holds a value ---------------------------------------

BELOW_A_VALUE = [
    ("WMPS_SOLVER__METHOD__X", "1", "solver.method.x", "solver.method holds a value"),
    ("WMPS_MQTT__TLS__CA_FILE", "ca.pem", "mqtt.tls.ca_file", "mqtt.tls holds a value"),
    ("WMPS_CALIBRATION__X", "1", "calibration.x", "calibration holds a value"),
    ("WMPS_MQTT__PORT__X__Y", "1", "mqtt.port.x.y", "mqtt.port holds a value"),
    ("WMPS_MQTT__HOTS__X", "1", "mqtt.hots.x", ""),  # below an unknown key
]


@pytest.mark.parametrize("command", COMMANDS)
@pytest.mark.parametrize(
    ("variable", "value", "key", "why"), BELOW_A_VALUE, ids=[b[0] for b in BELOW_A_VALUE]
)
def test_a_variable_below_a_value_is_an_unknown_key_named_as_the_variable(
    tmp_path: Path, command: str, variable: str, value: str, key: str, why: str
) -> None:
    """pydantic-settings made a table of the value it goes below: the file's key was blamed
    for it (``solver.method: Input should be 'auto', ...``; ``mqtt.tls: expected true or
    false, got {...}``), or the value was said to be null (``WMPS_CALIBRATION__X=1``)."""
    text = ONE_TRANSMITTER + '\n[solver]\nmethod = "auto"\n\n[mqtt]\ntls = false\nport = 1883\n'
    problems = refused(command, write_config(tmp_path, text), {variable: value})
    assert problems == [(key, f"unknown key (environment variable {variable})" + (
        f": {why}, not a table" if why else ""))], problems  # fmt: skip


@pytest.mark.parametrize("command", COMMANDS)
def test_a_variable_below_a_value_set_too_is_still_an_unknown_key(
    tmp_path: Path, command: str
) -> None:
    """``WMPS_MQTT__TLS=true`` beside it: pydantic-settings dropped the one below, and the
    problem said it was set to null."""
    env = {"WMPS_MQTT__TLS": "true", "WMPS_MQTT__TLS__CA_FILE": "ca.pem"}
    problems = refused(command, write_config(tmp_path, ONE_TRANSMITTER), env)
    message = (
        "unknown key (environment variable WMPS_MQTT__TLS__CA_FILE): mqtt.tls holds a value, "
        "not a table"
    )
    assert problems == [("mqtt.tls.ca_file", message)], problems


def test_an_element_of_a_list_below_a_table_is_set_with_its_list(tmp_path: Path) -> None:
    """As a top-level list's: only its whole list, as JSON (and no table is left behind,
    empty, to be reported as missing its keys)."""
    env = {"WMPS_EXTRINSIC_COVARIANCE__MATRIX__0": "1"}
    problems = refused("check-config", write_config(tmp_path, ONE_TRANSMITTER), env)
    assert problems == [(
        "extrinsic_covariance.matrix",
        "WMPS_EXTRINSIC_COVARIANCE__MATRIX__0: a list is set whole, as JSON in "
        "WMPS_EXTRINSIC_COVARIANCE__MATRIX, not by element",
    )], problems  # fmt: skip


def test_a_table_variable_that_is_no_table_says_what_it_is(tmp_path: Path) -> None:
    path = write_config(tmp_path, ONE_TRANSMITTER)
    problems = refused("check-config", path, {"WMPS_MQTT": "null"})
    assert problems == [("mqtt", "WMPS_MQTT: expected a table, as a JSON object {...}, got null")]
    # one of its keys set as well is dropped with it (it said "expected a table ... null")
    problems = refused("check-config", path, {"WMPS_MQTT": "null", "WMPS_MQTT__PORT": "1"})
    assert sorted(problems) == [
        ("mqtt", "WMPS_MQTT: expected a table, as a JSON object {...}, got null"),
        ("mqtt.port", "WMPS_MQTT__PORT: not applied, as WMPS_MQTT sets mqtt"),
    ], problems


# -- bug: a topic prefix or client id longer than MQTT takes -----------------------------


#: What MQTT takes (65535 bytes) less what the service adds to each (the commands/replay.py
#: client id, a pose topic of a 128-character name: `Topics.pose`).
REPLAY_CLIENT_SUFFIX = "-replay"
TOPIC_PREFIX_BYTES = 65535 - len("/objects/") - 128 - len("/pose")
CLIENT_ID_BYTES = 65535 - len(REPLAY_CLIENT_SUFFIX)


def utf8_text(size: int) -> str:
    """Text of exactly `size` bytes of UTF-8, fewer characters (2 bytes each, and 'a')."""
    return "\u00e9" * (size // 2) + "a" * (size % 2)


@pytest.mark.parametrize("command", COMMANDS)
@pytest.mark.parametrize(
    ("key", "limit", "why"),
    [
        ("topic_prefix", TOPIC_PREFIX_BYTES,
         "MQTT's 65535 for a topic, less 142 for /objects/<name>/pose"),
        ("client_id", CLIENT_ID_BYTES, "MQTT's 65535, less replay's '-replay'"),
    ],
)  # fmt: skip
def test_a_prefix_or_client_id_longer_than_mqtt_takes_is_refused(
    tmp_path: Path, command: str, key: str, limit: int, why: str
) -> None:
    """Counted in characters (or not at all for the prefix), they passed check-config and
    run never connected: an ERROR traceback on every retry."""
    path = write_config(tmp_path, ONE_TRANSMITTER)
    variable = f"WMPS_MQTT__{key.upper()}"
    problems = refused(command, path, {variable: utf8_text(limit + 1)})
    assert said(problems, f"mqtt.{key} (from environment variable {variable})",
                f"is {limit + 1} bytes of UTF-8: at most {limit} ({why}"), problems  # fmt: skip
    assert all(len(message) < 400 for _, message in problems)  # not the whole value
    done = wmps_acq("check-config", path, {variable: utf8_text(limit)})
    assert done.returncode == 0, done.stderr[-2000:]


async def test_the_longest_prefix_and_client_ids_are_what_a_broker_takes(
    mosquitto: MosquittoBroker,
) -> None:
    """At the limits, the longest topic (a pose of a 128-character name) and client id
    (derived from the prefix, and replay's) are MQTT's 65535 bytes, and a broker takes
    them."""
    prefix = "wmps-" + utf8_text(TOPIC_PREFIX_BYTES - 5)  # a "-": the id has its hash too
    mqtt = MqttConfig(topic_prefix=prefix)
    topic = Topics(prefix).pose("n" * 128)
    assert len(topic.encode()) == 65535
    derived = mqtt.effective_client_id + REPLAY_CLIENT_SUFFIX
    assert len(derived.encode()) <= 65535
    own = MqttConfig(client_id=utf8_text(CLIENT_ID_BYTES)).effective_client_id
    assert len((own + REPLAY_CLIENT_SUFFIX).encode()) == 65535
    for identifier in (derived, own + REPLAY_CLIENT_SUFFIX):
        async with aiomqtt.Client(mosquitto.host, mosquitto.port, identifier=identifier) as c:
            await c.subscribe(Topics(prefix).all_poses, qos=1)
            await c.publish(topic, b"{}", qos=1)
            async with asyncio.timeout(10.0):
                message = await anext(aiter(c.messages))
            assert message.topic.value == topic


# -- bug: two inputs on one port ---------------------------------------------------------


def kernel_takes_both(binds: tuple[str, str]) -> bool:
    """Whether both binds succeed at once, each socket made as the UDP driver makes it."""
    sockets = []
    try:
        for bind in binds:
            host, port = parse_host_port(bind)
            sockets.append(socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET,
                                         socket.SOCK_DGRAM))  # fmt: skip
            sockets[-1].bind((host, port))
    except OSError:
        return False
    finally:
        for s in sockets:
            s.close()
    return True


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET6, socket.SOCK_DGRAM) as s:  # free for both families
        s.bind(("::", 0))
        port: int = s.getsockname()[1]
    return port


BIND_PAIRS = [
    ("0.0.0.0", "127.0.0.1"), ("127.0.0.1", "0.0.0.0"), ("[::]", "0.0.0.0"),
    ("0.0.0.0", "[::]"), ("[::]", "127.0.0.1"), ("[::1]", "[::]"), ("[::1]", "127.0.0.1"),
    ("[::1]", "0.0.0.0"), ("127.0.0.1", "127.0.0.2"), ("[::ffff:127.0.0.1]", "127.0.0.1"),
    ("0.0.0.0", "localhost"), ("127.0.0.1", "127.0.0.1"), ("[::]", "[::]"),
]  # fmt: skip


def inputs_text(*binds: str) -> str:
    return "".join(f'[[inputs]]\nkind = "udp"\nbind = "{b}"\n\n' for b in binds)


@pytest.mark.parametrize(("a", "b"), BIND_PAIRS)
def test_two_inputs_are_refused_where_the_kernel_refuses_their_binds(
    tmp_path: Path, a: str, b: str
) -> None:
    """A wildcard and an address on one port passed check-config, and run failed with
    "Address already in use"; the verdict is the kernel's, dual-stack or not."""
    from wmps_acq.config import ConfigFileError, load_config

    port = free_udp_port()
    binds = (f"{a}:{port}", f"{b}:{port}")
    transmitter = ONE_TRANSMITTER.split("[[transmitters]]")[1]
    path = write_config(tmp_path, inputs_text(*binds) + "[[transmitters]]" + transmitter)
    if kernel_takes_both(binds):
        load_config(path)
        return
    with pytest.raises(ConfigFileError) as caught:
        load_config(path)
    [(key, message)] = caught.value.problems
    assert key == "inputs"
    assert message.startswith(f"inputs[1] binds {binds[1]}")
    assert "inputs[0]" in message


@pytest.mark.parametrize("command", COMMANDS)
def test_a_wildcard_and_an_address_on_one_port_are_refused(tmp_path: Path, command: str) -> None:
    port = free_udp_port()
    transmitter = ONE_TRANSMITTER.split("[[transmitters]]")[1]
    text = inputs_text(f"0.0.0.0:{port}", f"127.0.0.1:{port}") + "[[transmitters]]" + transmitter
    problems = refused(command, write_config(tmp_path, text))
    assert problems == [("inputs", (
        f"inputs[1] binds 127.0.0.1:{port}, a port inputs[0] (0.0.0.0:{port}) takes already: "
        "a wildcard address (0.0.0.0, [::]) listens on every address of its family"
    ))], problems  # fmt: skip


def test_inputs_on_port_0_each_get_a_port_of_their_own(tmp_path: Path) -> None:
    """Port 0 lets the OS choose: two such inputs were refused as one port bound twice."""
    transmitter = ONE_TRANSMITTER.split("[[transmitters]]")[1]
    text = inputs_text("127.0.0.1:0", "127.0.0.1:0", "[::]:0", "0.0.0.0:0")
    path = write_config(tmp_path, text + "[[transmitters]]" + transmitter)
    done = wmps_acq("check-config", path)
    assert done.returncode == 0, done.stderr
    assert kernel_takes_both(("127.0.0.1:0", "127.0.0.1:0"))


# -- bug: a type error that did not say what was found -----------------------------------

#: A value of each TOML type (as written in a file), and how a message names it.
OF_EACH_TYPE = [
    ("5", "got 5"), ("1.5", "got 1.5"), ("true", "got true"), ('"x"', "got the string 'x'"),
    ("[1]", "got a list [1]"), ("{ a = 1 }", "got a table {'a': 1}"),
    ("2026-01-01", "got the date 2026-01-01"),
]  # fmt: skip
TABLES: dict[str, type[BaseModel]] = {"mqtt": MqttConfig, "solver": SolverConfig,
          "assembler": AssemblerConfig,
          "tracking": TrackingConfig}  # fmt: skip


@pytest.mark.parametrize("table", list(TABLES))
def test_every_type_error_names_the_value_found(tmp_path: Path, table: str) -> None:
    """docs/configuration.md: "The message names the type expected and the value found";
    pydantic's own ("mqtt.host: Input should be a valid string") did not."""
    from wmps_acq.config import ConfigFileError, load_config

    for key in TABLES[table].model_fields:
        for value, found in OF_EACH_TYPE:
            text = ONE_TRANSMITTER + f"\n[{table}]\n{key} = {value}\n"
            if key in ("password", "keyfile"):
                text += 'username = "u"\n' if key == "password" else 'certfile = "c"\n'
            try:
                load_config(write_config(tmp_path, text))
            except ConfigFileError as exc:
                messages = [m for k, m in exc.problems if k == f"{table}.{key}"]
            else:
                continue
            for message in messages:
                if "file not found" in message or "needs tls" in message:
                    continue  # a file name, or a key that needs another: valid as it is
                assert "Input should" not in message, (key, value, message)
                if key == "password":  # never printed
                    assert value.strip('"') not in message.replace("(not shown", ""), message
                    assert "(not shown: secret)" in message, message
                else:
                    assert found in message, (key, value, message)


@pytest.mark.parametrize("command", COMMANDS)
@pytest.mark.parametrize(
    ("text", "env", "key", "message"),
    [
        (ONE_TRANSMITTER + "\n[mqtt]\nhost = 5\n", {}, "mqtt.host", "expected a string, got 5"),
        (ONE_TRANSMITTER.replace("[[inputs]]", "[inputs]"), {}, "inputs",
         "expected a list, got a table {'kind': 'udp', 'bind': '127.0.0.1:0'}: write each "
         "entry as a [[inputs]] table ([inputs] is one table)"),
        (ONE_TRANSMITTER, {"WMPS_MQTT__TLS": "maybe"},
         "mqtt.tls (from environment variable WMPS_MQTT__TLS)", "expected true or false, got "
         "'maybe'"),
        (ONE_TRANSMITTER + '\n[solver]\nmethod = "fast"\n', {}, "solver.method",
         "expected 'auto', 'conventional', 'three_point', 'six_point' or 'all_planes', got the "
         "string 'fast'"),
    ],
    ids=["host", "inputs as a table", "a flag from the environment", "method"],
)  # fmt: skip
def test_a_type_error_names_the_value_found(
    tmp_path: Path, command: str, text: str, env: dict[str, str], key: str, message: str
) -> None:
    problems = refused(command, write_config(tmp_path, text), env)
    assert problems == [(key, message)], problems


@pytest.mark.parametrize("kind", ["udp", "serial"])
def test_every_type_error_of_an_input_names_the_value_found(tmp_path: Path, kind: str) -> None:
    from wmps_acq.config import ConfigFileError, load_config

    model: type[BaseModel] = UdpInputConfig if kind == "udp" else SerialInputConfig
    own = 'kind = "udp"\nbind = "127.0.0.1:0"\n' if kind == "udp" else SERIAL
    for key in model.model_fields:
        if key == "kind":
            continue
        for value, found in OF_EACH_TYPE:
            table = "\n".join(line for line in own.splitlines() if not line.startswith(key))
            text = ONE_TRANSMITTER.replace('kind = "udp"\nbind = "127.0.0.1:0"\n',
                                           f"{table}\n{key} = {value}\n")  # fmt: skip
            try:
                load_config(write_config(tmp_path, text))
            except ConfigFileError as exc:
                messages = [m for k, m in exc.problems if k == f"inputs[0].{key}"]
            else:
                continue
            plain = found.replace("the string ", "")  # bind's own message: got 'x'
            for message in messages:
                assert "Input should" not in message, (key, value, message)
                assert found in message or plain in message, (key, value, message)
