"""Recording what arrives at the inputs (`wmps-acq record`), and a tap for the live service.

The frames are stored raw (docs/recording-format.md) with each arrival's host
receive time and input name, so that `wmps-acq replay` feeds the pipeline the
arrivals a live service would have seen, with the same host times.

Where the work happens:

* `ArrivalRecorder.add` runs on the event loop and only packs what the file
  gets of the arrival (host time, input, frames) into a pending buffer; a
  writer thread of the recorder's own (a daemon, not the default executor)
  takes it, writes it with `RecordingWriter` and flushes to the operating
  system at least every `FLUSH_INTERVAL_S`. A stalled disk therefore never
  stalls the inputs; if it stays stalled, arrivals beyond `MAX_PENDING_FRAMES`
  not yet written (pending or in the thread's hands) are dropped and counted
  (memory bound), and a write error ends the recording with `RecordingError`.
  Closing waits `CLOSE_TIMEOUT_S` at most for the thread (a stalled disk must
  not hang a shutdown); what it has not written by then is counted unrecorded
  and logged. The file is created only once the inputs are open.
* `Recorder` is the `record` command: open the configured inputs, record until
  stopped or for N seconds, no solving.
* `RecordingTap` wraps one transport of the live `Service` so that the file
  holds exactly the arrivals the service ingested (`run` with recording, and
  the live-versus-replay acceptance test).
"""

from __future__ import annotations

import asyncio
import contextlib
import datetime as dt
import logging
import queue
import socket
import struct
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Any, ClassVar, Self

from drivers.base import Arrival, Transport
from drivers.recording import RecordingWriter
from wmps_acq.config import ServiceConfig
from wmps_acq.errors import RecordingError
from wmps_acq.publish.mqtt import package_version
from wmps_acq.service.inputs import transport_for
from wmps_acq.service.progress import Progress, human_bytes

log = logging.getLogger(__name__)

#: Frames accepted but not yet written at most (queued or in the writer thread's hands:
#: about 45 MB of memory for 40-byte sweep frames, 16 a datagram, 60 MB at one a
#: datagram): beyond, a stalled disk would eat the machine's memory, so further arrivals
#: are dropped and counted.
MAX_PENDING_FRAMES = 1 << 20
#: Closing the recorder waits this long at most for the writer thread to write what is
#: pending and close the file (s). A stalled disk must not hold up a shutdown: systemd's
#: TimeoutStopSec is 10 s and the MQTT stop may take 5 of them. What the thread has not
#: flushed by then is counted unrecorded and logged; the thread, blocked, is left behind.
CLOSE_TIMEOUT_S = 1.5
#: The writer pushes its buffer to the operating system at least this often (s): what a
#: crash of the recorder can lose (the OS's own write-back is not ours to bound).
FLUSH_INTERVAL_S = 0.5
#: Value of the header's ``"format"`` key.
HEADER_FORMAT = "wmps-acq-recording-header/1"

#: The pending arrivals are packed into chunks of about this many bytes, one record per
#: arrival: `_ARRIVAL`, the frames' lengths (a byte each, or 4 where a frame is longer
#: than 255 bytes), the frames. Held so, they take little more memory than their frames'
#: bytes, however few frames an arrival has (as `Arrival` objects with their decoded
#: messages they took 4 to 10 times as much).
CHUNK_BYTES = 1 << 16
#: host_time_s, source index, number of frames, bytes per length.
_ARRIVAL = struct.Struct("<dIIB")


def recording_header(
    config: ServiceConfig, inputs: list[str], *, command: str = "wmps-acq record"
) -> dict[str, Any]:
    """The header of a new recording: the configuration in force, software, start time.

    Secrets (the MQTT password) are masked by pydantic's JSON dump. The start
    time is given both in UTC and on the host's monotonic clock, the clock of
    the frames' ``host_time_s``, so the two can be related afterwards.
    """
    return {
        "format": HEADER_FORMAT,
        "command": command,
        "software": {"name": "wmps-acq", "version": package_version()},
        "started_utc": dt.datetime.now(dt.UTC).isoformat(),
        "started_monotonic_s": time.monotonic(),
        "host": socket.gethostname(),
        "inputs": inputs,
        "config": config.model_dump(mode="json"),
    }


class ArrivalRecorder:
    """Writes arrivals to a new recording off the event loop; ``async with`` it.

    The file is created (an existing one truncated) by the writer thread when
    `open_file` is called (`Recorder` does once its inputs are open, and
    `RecordingTap` once every tap of this recorder is), at the first arrival to
    be written, or at a clean exit with nothing written (an exit by an exception,
    such as an input that cannot be opened, then leaves an existing file alone).
    A file that cannot be created is a write error like any other.

    Counters (read them any time): ``frames`` and ``bytes`` accepted,
    ``written_frames`` written (at the end: in the OS's hands), ``dropped_frames``
    (memory bound hit), ``unrecorded_frames`` (arrived after writing failed: a live
    service goes on without recording them; or not in the OS's hands when the close
    gave up on a stalled disk), ``first_host_s`` / ``last_host_s`` (host times
    recorded).
    """

    def __init__(
        self,
        path: str | Path,
        header: dict[str, Any],
        *,
        max_pending_frames: int = MAX_PENDING_FRAMES,
        close_timeout_s: float = CLOSE_TIMEOUT_S,
    ) -> None:
        self.path = Path(path)
        self._header = header
        self._max_pending = max_pending_frames
        self._close_timeout_s = close_timeout_s
        # The loop's: the chunk being filled, and the sources' indices in the chunks.
        self._chunk = bytearray()
        self._sources: list[str] = []  # read by the writer thread (append only)
        self._source_index: dict[str, int] = {}
        self._wakeup = asyncio.Event()  # a chunk to hand over
        self._handover: asyncio.Task[None] | None = None
        self._closing = False
        self._taps: list[RecordingTap] = []
        self._open_taps: set[int] = set()
        # To the writer thread: chunks; b"" only wakes it, None stops it.
        self._queue: queue.SimpleQueue[bytes | None] = queue.SimpleQueue()
        self._open_wanted = False  # create the file even before a frame is to be written
        # Between the thread and the loop's `_abandon`, under `_lock` (never held in I/O).
        self._lock = threading.Lock()
        self._abandoned = False  # the close gave up on the thread: it counts no more
        self._flushed_frames = 0  # frames in the OS's hands at the last flush
        # The writer thread's own.
        self._writer: RecordingWriter | None = None
        self._thread: threading.Thread | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._finished = asyncio.Event()  # the thread is done (set on the loop)
        #: Set once the file is created.
        self.opened = asyncio.Event()
        #: Set when writing failed (``error`` says why); the recording is then over.
        self.failed = asyncio.Event()
        self.error: RecordingError | None = None
        self.frames = 0
        self.bytes = 0
        self.written_frames = 0
        self.dropped_frames = 0
        self.unrecorded_frames = 0
        self.first_host_s: float | None = None
        self.last_host_s: float | None = None
        self._frame_waiters: list[tuple[int, asyncio.Future[None]]] = []

    async def wait_frames(self, n: int) -> None:
        """Return once ``n`` frames were accepted (bound the wait with `asyncio.timeout`)."""
        if self.frames >= n:
            return
        waiter = asyncio.get_running_loop().create_future()
        self._frame_waiters.append((n, waiter))
        try:
            await waiter
        finally:
            self._frame_waiters.remove((n, waiter))

    @property
    def recorded_s(self) -> float:
        """Host time spanned by the frames recorded so far (s)."""
        if self.first_host_s is None or self.last_host_s is None:
            return 0.0
        return self.last_host_s - self.first_host_s

    def add(self, arrival: Arrival) -> None:
        """Queue one arrival for writing (on the event loop; O(frames), never blocks).

        Only what the file gets is kept, packed into the chunk being filled (see
        `CHUNK_BYTES`), not the `Arrival`, whose decoded messages weigh more than
        its frames.
        """
        frames = arrival.frames
        n = len(frames)
        if self.error is not None:
            self.unrecorded_frames += n
            return
        if self._closing or n == 0:
            return
        # frames accepted and not yet written: queued, or in the writer thread's hands
        if self.frames - self.written_frames + n > self._max_pending:
            if self.dropped_frames == 0:
                log.error("%s: the disk does not keep up, frames are dropped", self.path)
            self.dropped_frames += n
            return
        source = self._source_index.get(arrival.source)
        if source is None:
            source = self._source_index[arrival.source] = len(self._sources)
            self._sources.append(arrival.source)
        joined = b"".join(frames)
        try:
            lengths, width = bytes(map(len, frames)), 1
        except ValueError:  # a frame of 256 bytes or more
            lengths, width = struct.pack(f"<{n}I", *map(len, frames)), 4
        chunk = self._chunk
        chunk += _ARRIVAL.pack(arrival.host_time_s, source, n, width)
        chunk += lengths
        chunk += joined
        if len(chunk) >= CHUNK_BYTES:
            self._hand_over()
        else:
            self._wakeup.set()  # the hand-over task passes it on once the loop is idle
        self.frames += n
        self.bytes += len(joined)
        if self.first_host_s is None:
            self.first_host_s = arrival.host_time_s
        self.last_host_s = arrival.host_time_s
        for target, waiter in self._frame_waiters:
            if self.frames >= target and not waiter.done():
                waiter.set_result(None)

    def _hand_over(self) -> None:
        """Pass the chunk being filled to the writer thread (its exact size: a bytearray
        keeps room to grow)."""
        if self._chunk:
            self._queue.put(bytes(self._chunk))
            self._chunk = bytearray()

    async def _hand_over_when_idle(self) -> None:
        while True:
            await self._wakeup.wait()
            self._wakeup.clear()
            self._hand_over()

    def open_file(self) -> None:
        """Have the writer thread create the file now rather than at the first frame
        (once the inputs are open: a start that fails then leaves an existing file alone)."""
        self._open_wanted = True
        self._queue.put(b"")

    def _add_tap(self, tap: RecordingTap) -> None:
        self._taps.append(tap)

    def _tap_opened(self, tap: RecordingTap) -> None:
        """Create the file once every tap of this recorder has its input open."""
        self._open_taps.add(id(tap))
        if all(id(t) in self._open_taps for t in self._taps):
            self.open_file()

    async def __aenter__(self) -> Self:
        self._loop = asyncio.get_running_loop()
        self._handover = asyncio.create_task(
            self._hand_over_when_idle(), name=f"recorder:{self.path}"
        )
        # A thread of our own, a daemon: one blocked in a write on a stalled disk must
        # hold up neither the default executor's join at the end of `asyncio.run` nor the
        # interpreter's exit.
        self._thread = threading.Thread(
            target=self._run, name=f"recorder:{self.path}", daemon=True
        )
        self._thread.start()
        return self

    async def __aexit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        """Write what is pending and close the file, waiting `CLOSE_TIMEOUT_S` at most (what a
        stalled disk has not taken by then is counted unrecorded and logged); raises the
        write error if there was one."""
        self._closing = True
        if self._handover is not None:
            self._handover.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._handover
        if self._thread is not None:
            if exc is None:
                self._open_wanted = True  # nothing arrived: an empty recording
            self._hand_over()
            self._queue.put(None)
            try:
                async with asyncio.timeout(self._close_timeout_s):
                    await self._finished.wait()
            except TimeoutError:
                pass
            finally:
                if not self._finished.is_set():
                    self._abandon()
        if self.error is not None and exc is None:
            raise self.error

    def _abandon(self) -> None:
        """Give up on a writer thread that a stalled disk holds: count and log what it did
        not get into the OS's hands (on the loop)."""
        with self._lock:
            self._abandoned = True
            self.written_frames = self._flushed_frames
            lost = self.frames - self.written_frames
            self.unrecorded_frames += lost
        what = f"{lost} frames are not recorded" if lost else "no frame is missing"
        log.error(
            "%s: the disk did not take the end of the recording within %.1f s of the stop; %s",
            self.path, self._close_timeout_s, what,
        )  # fmt: skip

    # ------------------------------------------------------------ writer thread
    def _run(self) -> None:
        """The writer thread: create the file when wanted, write the chunks handed over,
        flush at least every `FLUSH_INTERVAL_S`, close at the stop; an error ends it."""
        try:
            error: RecordingError | None = None
            try:
                self._write_until_stopped()
            except RecordingError as exc:
                error = exc
            except OSError as exc:  # flush, close (the writer wraps its writes' errors)
                error = RecordingError(f"cannot write to recording {self.path}: {exc}")
            except Exception as exc:  # a bug: it must still end the recording, not hang it
                log.exception("recording %s: the writer thread failed", self.path)
                error = RecordingError(f"recording {self.path} failed: {exc!r}")
            finally:
                writer, self._writer = self._writer, None
                if writer is not None:  # after an error or when abandoned: release the fd
                    with contextlib.suppress(OSError):
                        writer.close()
            if error is not None:
                with self._lock:
                    abandoned = self._abandoned
                    if not abandoned:
                        self.error = error
                if not abandoned:  # else the stop is over: nobody is told any more
                    log.error("%s; the recording stops here", error)
                    self._call_loop(self.failed.set)
        finally:
            self._call_loop(self._finished.set)

    def _call_loop(self, callback: Callable[[], None]) -> None:
        loop = self._loop
        if loop is not None:
            with contextlib.suppress(RuntimeError):  # closed: the thread was abandoned
                loop.call_soon_threadsafe(callback)

    def _write_until_stopped(self) -> None:
        last_flush = time.monotonic()
        unflushed = 0  # frames written since the last flush
        while True:
            timeout = None
            if unflushed:
                timeout = max(0.0, last_flush + FLUSH_INTERVAL_S - time.monotonic())
            try:
                chunk = self._queue.get(timeout=timeout)
            except queue.Empty:  # the flush is due
                chunk = b""
            if self._abandoned:
                return
            stop = chunk is None  # everything handed over before it is written
            if self._writer is None and (chunk or self._open_wanted):
                self._writer = RecordingWriter(self.path, self._header)
                self._call_loop(self.opened.set)
            writer = self._writer
            if chunk:
                assert writer is not None
                written = self._write_chunk(writer, chunk)
                if written is None:
                    return
                unflushed += written
            chunk = b""  # let go of it while waiting for the next one
            if writer is None:
                if stop:
                    return
                continue
            if stop:
                writer.close()  # the last flush: may fail too
                self._flushed(unflushed)
                return
            now = time.monotonic()
            if unflushed and now - last_flush >= FLUSH_INTERVAL_S:
                writer.flush()
                last_flush = now
                self._flushed(unflushed)
                unflushed = 0

    def _write_chunk(self, writer: RecordingWriter, chunk: bytes) -> int | None:
        """Write the arrivals packed in ``chunk``: the frames written, None if the close
        gave up on the thread meanwhile."""
        pos, frames = 0, 0
        while pos < len(chunk):
            host_time_s, source_index, n, width = _ARRIVAL.unpack_from(chunk, pos)
            pos += _ARRIVAL.size
            if width == 1:
                lengths: Iterable[int] = chunk[pos : pos + n]
            else:
                lengths = struct.unpack_from(f"<{n}I", chunk, pos)
            pos += width * n
            source = self._sources[source_index]
            for length in lengths:
                writer.write(host_time_s, source, chunk[pos : pos + length])
                pos += length
            if not self._written(n):
                return None
            frames += n
        return frames

    def _written(self, frames: int) -> bool:
        """Count ``frames`` written; False if the close gave up on the thread meanwhile."""
        with self._lock:
            if self._abandoned:
                return False
            self.written_frames += frames
            return True

    def _flushed(self, frames: int) -> None:
        with self._lock:
            self._flushed_frames += frames


class RecordingTap(Transport):
    """A transport passing ``inner``'s arrivals through unchanged while recording them.

    The counters are ``inner``'s own (shared `accounting` and `inputs`, and
    `stats` is the inner transport's plus the recording's), so the service's
    health reads as without the tap. Its own `state` is the inner one's at open;
    a reconnecting inner transport's later states are in `stats`.
    """

    kind: ClassVar[str] = "recording-tap"

    def __init__(self, inner: Transport, recorder: ArrivalRecorder) -> None:
        super().__init__(inner.name)
        self.inner = inner
        self.recorder = recorder
        self.accounting = inner.accounting
        self.inputs = inner.inputs
        recorder._add_tap(self)

    async def _open(self) -> None:
        await self.inner.open()
        self.state = self.inner.state
        self.recorder._tap_opened(self)  # the last input open: the file is created

    async def _close(self) -> None:
        await self.inner.close()

    async def _recv_internal(self) -> Arrival | None:
        arrival = await self.inner.recv()
        if arrival is not None:
            self.recorder.add(arrival)
        return arrival

    def stats(self) -> dict[str, Any]:
        """The inner transport's counters plus what was recorded, and whether recording
        failed (a full disk: the service goes on, its health says so)."""
        recorder = self.recorder
        return {
            **self.inner.stats(),
            "recording": {
                "path": str(recorder.path),
                "frames": recorder.frames,
                "written_frames": recorder.written_frames,
                "dropped_frames": recorder.dropped_frames,
                "unrecorded_frames": recorder.unrecorded_frames,
                "error": None if recorder.error is None else str(recorder.error),
            },
        }


@dataclass(frozen=True)
class RecordSummary:
    """What one `Recorder.run` stored."""

    path: Path
    frames: int
    bytes: int
    dropped_frames: int
    wall_s: float
    recorded_s: float
    #: Accepted but never written: the disk stalled at the stop (`CLOSE_TIMEOUT_S`).
    unrecorded_frames: int = 0


class Recorder:
    """`wmps-acq record`: the configured inputs into a recording file, no solving."""

    def __init__(
        self,
        config: ServiceConfig,
        path: str | Path,
        *,
        transports: list[Transport] | None = None,
        progress: Progress | None = None,
    ) -> None:
        self.config = config
        self.path = Path(path)
        self.transports = (
            transports if transports is not None else [transport_for(c) for c in config.inputs]
        )
        self.progress = progress
        #: Set once every input is open and read (frames are being recorded; the writer
        #: thread creates the file then: `failed` is set if it cannot).
        self.ready = asyncio.Event()
        self.recorder: ArrivalRecorder | None = None

    async def run(self, stop: asyncio.Event, seconds: float | None = None) -> RecordSummary:
        """Record until ``stop`` is set or ``seconds`` have passed since the inputs opened.

        Raises `TransportError` when an input cannot be opened (before the file
        is created: an existing one is left alone) and `RecordingError` when the
        file cannot be created or written.
        """
        async with contextlib.AsyncExitStack() as stack:
            for transport in self.transports:
                await stack.enter_async_context(transport)
            header = recording_header(self.config, [t.name for t in self.transports])
            recorder = await stack.enter_async_context(ArrivalRecorder(self.path, header))
            recorder.open_file()  # the inputs are open
            self.recorder = recorder
            started = time.monotonic()
            async with asyncio.TaskGroup() as group:
                tasks = [
                    group.create_task(self._read(t, recorder), name=f"record:{t.name}")
                    for t in self.transports
                ]
                if self.progress is not None:
                    tasks.append(group.create_task(self._show(recorder, started)))
                self.ready.set()
                log.info("recording %s to %s", ", ".join(t.name for t in self.transports),
                         self.path)
                await _first_of(stop, recorder.failed, timeout_s=seconds)
                for task in tasks:
                    task.cancel()
        summary = RecordSummary(
            self.path,
            recorder.frames,
            recorder.bytes,
            recorder.dropped_frames,
            time.monotonic() - started,
            recorder.recorded_s,
            recorder.unrecorded_frames,
        )
        if self.progress is not None:
            self.progress.done(_status(summary.frames, summary.bytes, summary.wall_s) + " - done")
        return summary

    @staticmethod
    async def _read(transport: Transport, recorder: ArrivalRecorder) -> None:
        async for arrival in transport:
            recorder.add(arrival)
        log.warning("input %s ended", transport.name)

    async def _show(self, recorder: ArrivalRecorder, started: float) -> None:
        assert self.progress is not None
        while True:
            self.progress.update(
                _status(recorder.frames, recorder.bytes, time.monotonic() - started)
            )
            await asyncio.sleep(self.progress.interval_s)  # display rate, not synchronisation


def _status(frames: int, n_bytes: int, seconds: float) -> str:
    """Progress of a recording: the bytes are the frames' (the file adds 13 a frame)."""
    return f"{frames} frames ({human_bytes(n_bytes)} of frames), {seconds:.1f} s"


async def _first_of(*events: asyncio.Event, timeout_s: float | None) -> None:
    """Return when any of ``events`` is set or after ``timeout_s`` (None: no limit)."""
    waiters = [asyncio.create_task(e.wait()) for e in events]
    try:
        await asyncio.wait(waiters, timeout=timeout_s, return_when=asyncio.FIRST_COMPLETED)
    finally:
        for waiter in waiters:
            waiter.cancel()
        await asyncio.gather(*waiters, return_exceptions=True)
