"""SIGINT and SIGTERM before a command's event loop takes them over: remembered, not fatal.

`wmps_acq.cli` installs `EarlyStop` before it imports the command modules, so that from
the CLI's first line on SIGTERM no longer has its default action (the process ended with
-15 in the ~0.1-0.4 s of imports before a command ran, where systemd's stop right after a
start would log a failure) and SIGINT no longer raises a KeyboardInterrupt at an arbitrary
line. A command that declares ``HOLDS_EARLY_STOP`` (`run`: the contract's "exits 0" from
the first instant) takes it over and hands a stop already asked for to its loop; for the
others the CLI ends with "interrupted before the command started" or restores the
previous handlers before the command starts.
"""

from __future__ import annotations

import signal
import threading
from collections.abc import Callable
from types import FrameType
from typing import Any


class EarlyStop:
    """The first SIGINT or SIGTERM received since construction, kept until `restore`."""

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self) -> None:
        self.signum: int | None = None
        self._previous: dict[signal.Signals, Callable[[int, FrameType | None], Any] | int] = {}
        if threading.current_thread() is not threading.main_thread():
            return  # only the main thread may set them (and asyncio's loop needs it too)
        for signum in self.SIGNALS:
            previous = signal.signal(signum, self._handle)
            if previous is not None:  # None: not set from Python, so not to be restored
                self._previous[signum] = previous

    @property
    def requested(self) -> bool:
        return self.signum is not None

    def _handle(self, signum: int, frame: FrameType | None) -> None:
        if self.signum is None:
            self.signum = signum

    def restore(self) -> None:
        """The handlers from before construction back (idempotent)."""
        for signum, handler in self._previous.items():
            signal.signal(signum, handler)
        self._previous.clear()
