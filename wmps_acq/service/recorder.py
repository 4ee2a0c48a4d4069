"""Recording what arrives at the inputs (`wmps-acq record`), and a tap for the live service.

The frames are stored raw (docs/recording-format.md) with each arrival's host
receive time and input name, so that `wmps-acq replay` feeds the pipeline the
arrivals a live service would have seen, with the same host times.

Where the work happens:

* `ArrivalRecorder.add` runs on the event loop and only appends the arrival to
  a pending list (O(1)); a drain task hands the pending arrivals to a worker
  thread, which writes them with `RecordingWriter` and flushes to the
  operating system at least every `FLUSH_INTERVAL_S`. A stalled disk therefore
  never stalls the inputs; if it stays stalled, arrivals beyond
  `MAX_PENDING_FRAMES` are dropped and counted (memory bound), and a write
  error ends the recording with `RecordingError`.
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
import socket
import time
from collections.abc import Callable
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

#: Frames waiting for the writer thread at most (about 40 MB of sweeps): beyond, a stalled
#: disk would eat the machine's memory, so further arrivals are dropped and counted.
MAX_PENDING_FRAMES = 1 << 20
#: The writer pushes its buffer to the operating system at least this often (s): what a
#: crash of the recorder can lose (the OS's own write-back is not ours to bound).
FLUSH_INTERVAL_S = 0.5
#: Value of the header's ``"format"`` key.
HEADER_FORMAT = "wmps-acq-recording-header/1"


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

    Counters (read them any time): ``frames`` and ``bytes`` accepted,
    ``written_frames`` on disk (in the OS's hands), ``dropped_frames`` (memory
    bound hit), ``unrecorded_frames`` (arrived after writing failed: a live
    service goes on without recording them), ``first_host_s`` /
    ``last_host_s`` (host times recorded).
    """

    def __init__(
        self,
        path: str | Path,
        header: dict[str, Any],
        *,
        max_pending_frames: int = MAX_PENDING_FRAMES,
    ) -> None:
        self.path = Path(path)
        self._header = header
        self._max_pending = max_pending_frames
        self._writer: RecordingWriter | None = None
        self._pending: list[Arrival] = []
        self._pending_frames = 0
        self._wakeup = asyncio.Event()
        self._closing = False
        self._task: asyncio.Task[None] | None = None
        self._last_flush = 0.0
        self._unflushed = False  # records written since the last flush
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
        """Queue one arrival for writing (on the event loop; O(1), never blocks)."""
        n = len(arrival.frames)
        if self.error is not None:
            self.unrecorded_frames += n
            return
        if self._closing or n == 0:
            return
        if self._pending_frames + n > self._max_pending:
            if self.dropped_frames == 0:
                log.error("%s: the disk does not keep up, frames are dropped", self.path)
            self.dropped_frames += n
            return
        self._pending.append(arrival)
        self._pending_frames += n
        self.frames += n
        self.bytes += sum(len(f) for f in arrival.frames)
        if self.first_host_s is None:
            self.first_host_s = arrival.host_time_s
        self.last_host_s = arrival.host_time_s
        self._wakeup.set()
        for target, waiter in self._frame_waiters:
            if self.frames >= target and not waiter.done():
                waiter.set_result(None)

    async def __aenter__(self) -> Self:
        self._writer = await asyncio.to_thread(RecordingWriter, self.path, self._header)
        self._last_flush = time.monotonic()
        self._task = asyncio.create_task(self._drain(), name=f"recorder:{self.path}")
        return self

    async def __aexit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        """Write what is pending, close the file; raises the write error if there was one."""
        self._closing = True
        self._wakeup.set()
        try:
            if self._task is not None:
                with contextlib.suppress(RecordingError):  # kept in self.error
                    await self._task
        finally:
            writer, self._writer = self._writer, None
            if writer is not None:
                try:
                    await asyncio.to_thread(writer.close)  # the last flush: may fail too
                except (OSError, RecordingError) as error:
                    if self.error is None:
                        self.error = RecordingError(
                            f"cannot write to recording {self.path}: {error}"
                        )
                        log.error("%s", self.error)
        if self.error is not None and exc is None:
            raise self.error

    async def _drain(self) -> None:
        while True:
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(self._flush_due_s()):
                    await self._wakeup.wait()
            self._wakeup.clear()
            while self._pending:
                batch, self._pending, self._pending_frames = self._pending, [], 0
                await self._in_thread(self._write, batch)
            if self._flush_due_s() == 0.0:  # due, also when no arrival came after the last
                await self._in_thread(self._flush_if_due)
            if self._closing:
                return

    def _flush_due_s(self) -> float | None:
        """Seconds until written records must be pushed to the OS; None: nothing to push."""
        if not self._unflushed:
            return None
        return max(0.0, self._last_flush + FLUSH_INTERVAL_S - time.monotonic())

    async def _in_thread(self, work: Callable[..., None], *args: Any) -> None:
        """Run a write in the worker thread; its error ends the recording (raised)."""
        try:
            await asyncio.to_thread(work, *args)
        except RecordingError as exc:
            log.error("%s; the recording stops here", exc)
            self.error = exc
            self._pending, self._pending_frames = [], 0
            self.failed.set()
            raise

    def _write(self, batch: list[Arrival]) -> None:
        """Worker thread: append the batch, flush if the last flush is old enough."""
        writer = self._writer
        if writer is None:
            return
        for arrival in batch:
            for frame in arrival.frames:
                writer.write(arrival.host_time_s, arrival.source, frame)
            self.written_frames += len(arrival.frames)
        self._unflushed = True
        self._flush_if_due()

    def _flush_if_due(self) -> None:
        """Worker thread: push the written records to the OS if the last push is old enough."""
        now = time.monotonic()
        if self._writer is None or now - self._last_flush < FLUSH_INTERVAL_S:
            return
        self._last_flush = now
        self._unflushed = False
        try:
            self._writer.flush()
        except OSError as exc:
            raise RecordingError(f"cannot write to recording {self.path}: {exc}") from exc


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

    async def _open(self) -> None:
        await self.inner.open()
        self.state = self.inner.state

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
        #: Set once every input is open and the file is created (frames are being recorded).
        self.ready = asyncio.Event()
        self.recorder: ArrivalRecorder | None = None

    async def run(self, stop: asyncio.Event, seconds: float | None = None) -> RecordSummary:
        """Record until ``stop`` is set or ``seconds`` have passed since the inputs opened.

        Raises `TransportError` when an input cannot be opened (before the file
        is created) and `RecordingError` when the file cannot be written.
        """
        async with contextlib.AsyncExitStack() as stack:
            for transport in self.transports:
                await stack.enter_async_context(transport)
            header = recording_header(self.config, [t.name for t in self.transports])
            recorder = await stack.enter_async_context(ArrivalRecorder(self.path, header))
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
