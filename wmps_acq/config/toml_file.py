"""Reading TOML with operator-facing errors, and writing the small TOML we emit.

tomli-w is not a dependency: the calibration file is a handful of tables of
numbers and strings, written here by hand. Floats are written with `repr`,
which round-trips every finite float exactly.
"""

from __future__ import annotations

import datetime as dt
import math
import re
import tomllib
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from wmps_acq.config.problems import ConfigFileError


def read_toml(path: str | Path) -> dict[str, Any]:
    """The parsed file; ConfigFileError (naming the file) if it is missing or not TOML."""
    try:
        with open(path, "rb") as f:
            return tomllib.load(f)
    except FileNotFoundError:
        message = "file not found"
    except IsADirectoryError:
        message = "is a directory, not a file"
    except OSError as exc:
        message = f"cannot read: {exc.strerror or exc}"
    except tomllib.TOMLDecodeError as exc:
        message = f"TOML syntax error: {exc}{_header_hint(path, str(exc))}"
    except UnicodeDecodeError as exc:
        message = f"not UTF-8 text: {exc.reason} at byte {exc.start}"
    raise ConfigFileError(str(path), [("", message)])


#: A table header, ``[name]`` or ``[[name]]`` (group 1 the brackets, 2 the name).
_HEADER = re.compile(r"^\s*(\[\[?)\s*([A-Za-z0-9_.-]+)\s*\]\]?\s*(?:#.*)?$")


def _header_hint(path: str | Path, error: str) -> str:
    """Why a header TOML refuses ("Cannot overwrite a value", "Cannot declare ('mqtt',)
    twice") clashes, where another header of that name says it: ``[processors]`` written
    for one entry and ``[[processors]]`` for the next, or one table given twice."""
    at = re.search(r"at line (\d+)", error)
    try:
        lines = Path(path).read_text(encoding="utf-8").splitlines()
    except (OSError, UnicodeDecodeError):
        return ""
    where = int(at[1]) - 1 if at else -1
    here = _HEADER.match(lines[where]) if 0 <= where < len(lines) else None
    if here is None:
        return ""
    brackets, name = here.groups()
    for number, line in enumerate(lines[:where], start=1):
        other = _HEADER.match(line)
        if other is None or other[2] != name:
            continue
        if other[1] != brackets:
            return (f": [{name}] and [[{name}]] are mixed (lines {number} and {where + 1}): "
                    f"write every entry as a [[{name}]] table")
        if brackets == "[":
            return (f": [{name}] is given twice (lines {number} and {where + 1}): "
                    "one table holds all its keys")
    return ""


def _string(text: str) -> str:
    out = []
    for ch in text:
        if ch in '"\\':
            out.append("\\" + ch)
        elif ord(ch) < 0x20 or ord(ch) == 0x7F:
            out.append(f"\\u{ord(ch):04x}")
        else:
            out.append(ch)
    return '"' + "".join(out) + '"'


def toml_value(value: Any) -> str:
    """One TOML value: bool, int, finite float, str, datetime/date, or an array of them."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if not math.isfinite(value):
            raise ValueError(f"refusing to write a non-finite float {value!r}")
        return repr(value)
    if isinstance(value, str):
        return _string(value)
    if isinstance(value, dt.date):  # datetime is a date too; isoformat is TOML syntax
        return value.isoformat()
    if isinstance(value, Sequence):
        return "[" + ", ".join(toml_value(v) for v in value) + "]"
    raise TypeError(f"cannot write {type(value).__name__} as TOML")


def toml_table(header: str, values: Mapping[str, Any]) -> str:
    """``[header]`` or ``[[header]]`` (pass the brackets) and its ``key = value`` lines.

    None values are left out: TOML has no null, and every optional key means
    "absent" when missing.
    """
    lines = [header]
    lines += [f"{key} = {toml_value(v)}" for key, v in values.items() if v is not None]
    return "\n".join(lines) + "\n"
