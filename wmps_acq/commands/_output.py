"""What the commands share about their output (not a command: the name's ``_``)."""

from __future__ import annotations

import os
import sys
from pathlib import Path

from wmps_acq.errors import ConfigError


def discard_stdout() -> None:
    """Point stdout at /dev/null: its reader went away (``wmps-acq ... | head``), and the
    interpreter's last flush of what is still buffered would raise BrokenPipeError again,
    as a traceback at exit."""
    os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())


def check_output_file(path: Path, option: str) -> None:
    """Refuse an output file that cannot be written, before the work and without
    creating it (a start that fails must leave an existing file alone): a ConfigError
    naming ``option`` for a directory, a missing directory or a name the system refuses
    (longer than NAME_MAX)."""
    try:
        is_directory = path.is_dir()
        directory = path.resolve().parent
        directory_exists = directory.is_dir()
    except OSError as exc:
        raise ConfigError(f"{option} {path}: not a usable file name ({exc.strerror})") from None
    if is_directory:
        raise ConfigError(f"{option} {path}: is a directory")
    if not directory_exists:
        raise ConfigError(f"{option} {path}: no such directory {directory}")
