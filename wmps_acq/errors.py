"""The one exception tree of wmps-acq.

Every error the package raises on purpose derives from `WmpsError`, so a caller
(the CLI, the service supervisor) can tell a user error from a bug. Causes are
chained with ``raise ... from``.
"""

from __future__ import annotations


def exception_leaves(error: BaseException) -> list[BaseException]:
    """The exceptions inside nested exception groups (what actually went wrong), in order;
    ``[error]`` itself when it is no group."""
    if isinstance(error, BaseExceptionGroup):
        return [leaf for sub in error.exceptions for leaf in exception_leaves(sub)]
    return [error]


class WmpsError(Exception):
    """Base of every error raised on purpose by wmps-acq."""


class GeometryError(WmpsError, ValueError):
    """A geometric input is not what the model needs (bad shape, not a rotation, ...)."""


class ConfigError(WmpsError):
    """A configuration file or environment override is invalid (user error, exit status 2)."""


class ProtocolError(WmpsError):
    """A WSP/1 message could not be encoded (decoding never raises: it counts)."""


class TransportError(WmpsError):
    """A transport (UDP socket, serial port, recording file) could not be opened or read."""


class RecordingError(TransportError):
    """A recording file is not in a format this version can read."""


class SolverError(WmpsError):
    """A solver worker could not be started, died, or its solve raised (the service goes on)."""


class CalibrationError(WmpsError):
    """A calibration session cannot determine the extrinsics; the message says what is missing."""
