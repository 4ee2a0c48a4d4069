"""The service's end of the pipe to a solver worker, on the event loop without blocking.

The worker reads and writes with a blocking `multiprocessing.connection.Connection`
(a plain process needs nothing else). The service must not: a blocking write of a
batch larger than the socket buffer waits for the worker to read it, and a worker
that stopped reading (hung, or stopped) would then hold the event loop, and with it
every input, forever. So the service speaks the same framing through asyncio's
streams: each message a pickle after a 4-byte big-endian signed length, or, above
2**31 - 1 bytes, after -1 and an 8-byte unsigned length (``Connection.send_bytes``).
"""

from __future__ import annotations

import asyncio
import pickle
import struct
from multiprocessing.reduction import ForkingPickler

_LENGTH = struct.Struct("!i")
_LONG_LENGTH = struct.Struct("!Q")
#: The longest message with a 4-byte length; longer ones carry -1 and an 8-byte one.
_MAX_SHORT = 0x7FFFFFFF


def write_message(writer: asyncio.StreamWriter, message: object) -> None:
    """Queue ``message`` on ``writer`` (never blocks: ``await writer.drain()`` waits for
    the worker to take it)."""
    data = ForkingPickler.dumps(message)
    n = len(data)
    if n > _MAX_SHORT:
        writer.write(_LENGTH.pack(-1) + _LONG_LENGTH.pack(n))
    else:
        writer.write(_LENGTH.pack(n))
    writer.write(data)


async def read_message(reader: asyncio.StreamReader) -> object:
    """The next message from ``reader``; `asyncio.IncompleteReadError` at the end of the
    stream (the worker is gone)."""
    (n,) = _LENGTH.unpack(await reader.readexactly(_LENGTH.size))
    if n == -1:
        (n,) = _LONG_LENGTH.unpack(await reader.readexactly(_LONG_LENGTH.size))
    return pickle.loads(await reader.readexactly(n))  # noqa: S301 (our own worker's reply)
