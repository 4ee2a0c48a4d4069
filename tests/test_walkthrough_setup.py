"""A new user's walkthrough of their own cell: the mistakes check-config should make
plain, and the emulator's summary when it is stopped with Ctrl-C.

Each case is what the walkthrough of a 6 m x 6 m cell with three transmitters ran into:
a message that pointed away from the one mistake made, or a unit slip that passed.
"""

from __future__ import annotations

import re
import signal
import socket
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import pytest

from tests.test_config import append, base_text, problems_of, replace, write_config
from wmps_acq.cli import main
from wmps_acq.config import load_config

SEED_SCENARIO = Path(__file__).resolve().parents[1] / "simulator" / "scenarios" / "liu2013.toml"
TX1_TRANSLATION = "translation_mm = [-702.5185, 2951.4057, -17.6213]"
TX2_TRANSLATION = "translation_mm = [-42.1087, -33.7295, 7.6584]"


def test_a_transmitter_id_used_twice_is_one_problem_at_the_second_id(tmp_path: Path) -> None:
    """It was reported beside a second one, that "the transmitters' stated uncertainty"
    overflowed the largest float, where no transmitter states any."""
    path = write_config(tmp_path, replace("id = 2", "id = 1")(base_text()))
    assert problems_of(path) == [
        ("transmitters[1].id", "duplicate transmitter id 1 already used at transmitters[0].id")
    ]


def test_a_calibration_file_that_is_not_there_is_the_one_problem(tmp_path: Path) -> None:
    """Extrinsics left to a calibration file not yet copied to the cell PC: the file not
    found is what matters, not every transmitter's rotation and translation "missing"
    (two transmitters: five lines, four of them noise)."""
    text = base_text()
    for line in text.splitlines():
        if line.startswith(("rotation = ", "translation_mm = ")):
            text = text.replace(line + "\n", "")
    path = write_config(tmp_path, 'calibration = "cal-2026.toml"\n' + text)
    assert problems_of(path) == [
        ("calibration", f"file not found: {tmp_path.resolve() / 'cal-2026.toml'}")
    ]


def test_a_calibration_file_not_there_beside_configured_extrinsics_is_still_reported(
    tmp_path: Path,
) -> None:
    path = write_config(tmp_path, 'calibration = "cal-2026.toml"\n' + base_text())
    assert [key for key, _ in problems_of(path)] == ["calibration"]


def test_transmitter_translations_in_metres_are_warned_about(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """The seed cell's translations typed in metres: every value is within its bounds, so
    the file was valid without a word, the two heads 3.06 "mm" apart."""
    metres = replace(TX1_TRANSLATION, "translation_mm = [-0.7025185, 2.9514057, -0.0176213]")
    metres2 = replace(TX2_TRANSLATION, "translation_mm = [-0.0421087, -0.0337295, 0.0076584]")
    path = write_config(tmp_path, metres2(metres(base_text())))
    [warning] = load_config(path).warnings()
    assert warning.startswith("transmitters[0] and transmitters[1] (ids 1, 2): translation_mm ")
    distance = re.search(r"translation_mm ([0-9.]+) mm apart", warning)
    assert distance
    # |T1 - T2| = |(-660.41, 2985.14, -25.28)| mm = 3057.4 mm, in metres
    assert float(distance[1]) == pytest.approx(3.057, abs=0.005)
    assert "in metres" in warning
    assert main(["check-config", str(path)]) == 0
    assert f"{path}: warning: transmitters[0] and transmitters[1]" in capsys.readouterr().out


def test_a_translation_copied_to_a_second_transmitter_is_warned_about(tmp_path: Path) -> None:
    path = write_config(tmp_path, replace(TX2_TRANSLATION, TX1_TRANSLATION)(base_text()))
    [warning] = load_config(path).warnings()
    assert "translation_mm 0 mm apart" in warning


def test_receiver_positions_in_metres_are_warned_about(tmp_path: Path) -> None:
    """A second target of 0.3 m x 0.2 m typed in metres spans 0.36 "mm": valid, and the
    service said only, after 10 s of no pose, that its crossings fit no pose."""
    tool = (
        "[[objects]]\nname = \"tool\"\nreceivers = [\n"
        "  { processor = 2, channel = 1, position_mm = [0.0, 0.0, 0.0] },\n"
        "  { processor = 2, channel = 2, position_mm = [0.3, 0.0, 0.0] },\n"
        "  { processor = 2, channel = 3, position_mm = [0.3, 0.2, 0.0] },\n"
        "]"
    )
    [warning] = load_config(write_config(tmp_path, append(tool)(base_text()))).warnings()
    assert warning.startswith("objects[1] ('tool'): its receivers span only 0.361 mm")
    assert "position_mm in metres?" in warning


def test_the_seed_setup_and_a_small_real_target_are_not_warned_about(tmp_path: Path) -> None:
    """The bounds leave real setups alone: a 20 mm three-receiver probe head is fine."""
    probe = (
        "[[objects]]\nname = \"probe_head\"\nreceivers = [\n"
        "  { processor = 2, channel = 1, position_mm = [0.0, 0.0, 0.0] },\n"
        "  { processor = 2, channel = 2, position_mm = [20.0, 0.0, 0.0] },\n"
        "  { processor = 2, channel = 3, position_mm = [0.0, 20.0, 5.0] },\n"
        "]"
    )
    assert load_config(write_config(tmp_path, append(probe)(base_text()))).warnings() == []


UNKNOWN = "unknown key (a typo? every key is listed in docs/configuration.md)"


@pytest.mark.parametrize(
    ("edit", "key", "hint"),
    [
        # a required key misspelt: its "missing" beside says which, this says why
        (replace("position_mm = [0.0000, 0.0000, 0.0000]", "postion_mm = [0.0, 0.0, 0.0]"),
         "objects[0].receivers[0].postion_mm", "; did you mean position_mm?"),
        (append('[mqtt]\nhots = "broker"'), "mqtt.hots", "; did you mean host?"),
        (append("[solver]\nwrkers = 2"), "solver.wrkers", "; did you mean workers?"),
        (append('[[inputs]]\nkind = "udp"\nbind = "0.0.0.0:6000"\nalow_sources = []'),
         "inputs[1].alow_sources", "; did you mean allow_sources?"),
        # a right key in the wrong table
        (append("[solver]\ndeadline_ms = 40"), "solver.deadline_ms",
         "; it is a key of [assembler]"),
        (lambda text: 'topic_prefix = "cell7"\n' + text, "topic_prefix",
         "; it is a key of [mqtt]"),
        # nothing like any key: no guess
        (lambda text: "colour = 1\n" + text, "colour", ""),
    ],
)
def test_an_unknown_key_is_named_with_the_key_it_is_close_to(
    tmp_path: Path, edit: Callable[[str], str], key: str, hint: str
) -> None:
    """``objects[0].receivers[1].postion_mm: unknown key (a typo? ...)`` left the user
    to compare it letter by letter with the docs' tables."""
    problems = problems_of(write_config(tmp_path, edit(base_text())))
    assert (key, UNKNOWN + hint) in problems, problems


def test_sim_stopped_with_ctrl_c_counts_the_datagrams_it_sent() -> None:
    """Its summary said "0 datagrams" beside the frames they held: the run's return value
    was lost with the KeyboardInterrupt."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.bind(("127.0.0.1", 0))
        sock.settimeout(60)
        port = sock.getsockname()[1]
        command = [sys.executable, "-m", "wmps_acq.cli", "sim", str(SEED_SCENARIO),
                   "--udp", f"127.0.0.1:{port}"]  # fmt: skip
        proc = subprocess.Popen(command, stderr=subprocess.PIPE, text=True)
        try:
            sock.recv(65536)  # it is sending
            received = 1
            proc.send_signal(signal.SIGINT)
            _, err = proc.communicate(timeout=60)
        finally:
            proc.kill()
            proc.wait()
        sock.setblocking(False)
        while True:
            try:
                sock.recv(65536)
            except BlockingIOError:
                break
            received += 1
    match = re.search(r"liu2013 \(interrupted\): (\d+) datagrams", err)
    assert match, err
    # every datagram sent arrived on loopback; the one being built when the signal came
    # counts as its frames do
    assert received <= int(match[1]) <= received + 1


@pytest.mark.parametrize(
    ("text", "hint"),
    [
        # one processor as [processors], the next as [[processors]] (either order)
        ("[processors]\nid = 1\n\n[[processors]]\nid = 2\n",
         ": [processors] and [[processors]] are mixed (lines 1 and 4): "
         "write every entry as a [[processors]] table"),
        ("[[processors]]\nid = 1\n\n[processors]\nid = 2\n",
         ": [processors] and [[processors]] are mixed (lines 1 and 4): "
         "write every entry as a [[processors]] table"),
        ('[mqtt]\nhost = "a"\n\n[mqtt]  # the port\nport = 1\n',
         ": [mqtt] is given twice (lines 1 and 4): one table holds all its keys"),
        ("x = = 1\n", ""),  # not about headers: tomllib's words alone
    ],
)
def test_a_toml_error_between_two_headers_names_both(
    tmp_path: Path, text: str, hint: str
) -> None:
    """tomllib says only "Cannot overwrite a value (at line 4, column 13)" at the second."""
    [(key, message)] = problems_of(write_config(tmp_path, text))
    assert key == ""
    assert message.startswith("TOML syntax error: ")
    assert message.endswith(")" + hint)
