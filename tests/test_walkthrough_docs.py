"""Every `wmps-acq ...` command line the documentation shows is one the CLI takes.

A new user copies these lines first; an option renamed or dropped in the code while
a page still shows it would fail them at the first step. The lines are taken from the
fenced blocks of the README, deploy/README.md and docs/*.md; a placeholder value
(``N``, ``X``, ``ID``, ``MM``) is given a number and an optional ``[--flag ...]`` is kept.
"""

from __future__ import annotations

import re
import shlex
from pathlib import Path

import pytest

from wmps_acq.cli import build_parser

ROOT = Path(__file__).resolve().parents[1]
PAGES = [ROOT / "README.md", ROOT / "deploy" / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
#: Placeholders the pages write for a number.
NUMBERS = {"N": "1", "X": "1", "ID": "1", "MM": "1"}


def documented_commands() -> list[tuple[str, str]]:
    """(page, command line) of every ``wmps-acq`` line in a fenced block."""
    found = []
    for page in PAGES:
        for block in re.findall(r"```[a-z]*\n(.*?)```", page.read_text(encoding="utf-8"), re.S):
            for line in block.replace("\\\n", " ").splitlines():
                line = re.sub(r"\s+#.*$", "", line.strip())  # a trailing comment
                if line.startswith("wmps-acq "):
                    found.append((page.relative_to(ROOT).as_posix(), line))
    return found


def test_the_pages_show_commands_of_every_kind() -> None:
    """The extraction finds what a reader sees (a regex gone blind would pass vacuously)."""
    shown = {shlex.split(line)[1] for _, line in documented_commands()}
    assert {"check-config", "run", "monitor", "record", "replay", "report", "calibrate",
            "sim"} <= shown  # fmt: skip


@pytest.mark.parametrize(("page", "line"), documented_commands())
def test_a_documented_command_line_parses(page: str, line: str) -> None:
    words = shlex.split(re.sub(r"\[(--[^\]]*)\]", r"\1", line))[1:]
    words = [NUMBERS.get(w, w) for w in words]
    try:
        build_parser().parse_args(words)
    except SystemExit as exc:  # argparse's way of refusing, with its message on stderr
        pytest.fail(f"{page}: `{line}` is refused by the CLI (exit {exc.code})")
