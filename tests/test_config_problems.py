"""Bad configurations as the console script meets them: `check-config` and `run` end with
exit status 2, each problem on its line naming the file and the key path, no traceback
(service contract section 1), and `check-config` prints every problem at once.

Each case is a configuration that once passed one of the layers (or crashed in one): the
two commands are run as processes, as an operator runs them.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from tests.test_config import INPUTS, base_text, write_config
from tests.test_config_calibration import INTRINSICS, calibrated, header
from wmps_acq.config import write_calibration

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
    # a run that does start must not reach a broker someone else's test runs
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
@pytest.mark.parametrize(("value", "shown"), [("[1]", "[1]"), ("{ a = 1 }", "{'a': 1}")])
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
