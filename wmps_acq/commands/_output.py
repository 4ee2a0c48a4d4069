"""What the commands share about their standard output (not a command: the name's ``_``)."""

from __future__ import annotations

import os
import sys


def discard_stdout() -> None:
    """Point stdout at /dev/null: its reader went away (``wmps-acq ... | head``), and the
    interpreter's last flush of what is still buffered would raise BrokenPipeError again,
    as a traceback at exit."""
    os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
