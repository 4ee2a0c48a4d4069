"""Replay of a recording through the service's `Pipeline` (`wmps-acq replay`).

Same poses as live, whatever the speed: the assembler's deadlines run only on
the recorded host receive times (`Pipeline.ingest` closes, before it feeds an
arrival, every cycle whose deadline passed by the arrival's recorded time), no
wall clock ever ticks the assembler here, and at the end of the recording
`Pipeline.flush` closes what is still open. ``speed`` only paces the reading
(`drivers.replay.ReplayTransport`: 1 real time, 0 or inf as fast as possible).

Task ownership, as in the live service: a reader (arrival -> `ingest`, on the
event loop) hands closed cycles through a bounded queue (backpressure: a
replay never drops a cycle) to the solver task, which solves each batch on the
live service's `ThreadSolver` and gives the encoded payloads to a
`PayloadSink`: `MqttSink` publishes as `run` does, `JsonlSink` writes one
payload per line.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from collections.abc import AsyncIterator, Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Protocol

from drivers.replay import ReplayTransport
from wmps_acq.assembler import CycleFrame
from wmps_acq.config import ServiceConfig
from wmps_acq.errors import RecordingError, SolverError
from wmps_acq.payloads import HealthPayload, PublisherStats, new_run_id
from wmps_acq.publish import MqttPublisher
from wmps_acq.service.faults import StageFaults
from wmps_acq.service.health import FitWarnings, compose_health, health_sleep_s
from wmps_acq.service.pipeline import Pipeline
from wmps_acq.service.progress import Progress
from wmps_acq.service.solving import Encoded, ThreadSolver

log = logging.getLogger(__name__)

#: Batches of closed cycles waiting for the solver at most; the reader waits beyond.
SOLVE_QUEUE_BATCHES = 256
#: Time allowed at the end of a replay for the broker to take what is queued (s).
DRAIN_TIMEOUT_S = 30.0
#: Bytes of a frame record besides the frame itself (tag, host time, source id, length).
_RECORD_OVERHEAD = 13


class PayloadSink(Protocol):
    """Where replayed payloads go, in cycle order (may wait: that is the backpressure)."""

    async def emit(self, messages: Sequence[Encoded]) -> None: ...


class MqttSink:
    """Publishes as `run` does (`MqttPublisher`: online/offline status, pose and point topics).

    Unlike live, a replay can produce payloads faster than any broker takes
    them; rather than let the bounded outbox drop the oldest, `emit` waits for
    the outbox to empty whenever it is half full (and, while the broker is
    unreachable, until it is back).
    """

    def __init__(
        self,
        publisher: MqttPublisher,
        health: Callable[[PublisherStats], HealthPayload] | None = None,
        health_interval_s: float = 5.0,
    ) -> None:
        self.publisher = publisher
        #: Composes a health report (``Replay.health``); published every interval and at the end.
        self.health = health
        self.health_interval_s = health_interval_s
        #: `running`'s ``stop`` was set while it waited for the broker at the end.
        self.interrupted = False

    async def emit(self, messages: Sequence[Encoded]) -> None:
        outbox = self.publisher.outbox
        limit = max(1, outbox.maxsize // 2)
        for m in messages:
            if len(outbox) >= limit:
                await outbox.wait_empty()
            self.publisher.publish_encoded(m.kind, m.name, m.payload)

    @contextlib.asynccontextmanager
    async def running(self, stop: asyncio.Event | None = None) -> AsyncIterator[MqttSink]:
        """Connected for the block; at its end everything queued is delivered (bounded
        by `DRAIN_TIMEOUT_S`, and cut short by ``stop``: `interrupted`), the offline
        status published and the client closed."""
        self.publisher.start()
        reporter = asyncio.create_task(self._report_health(), name="replay-health")
        try:
            yield self
            reporter.cancel()
            if self.health is not None:
                self.publisher.publish_health(self.health(self.publisher.stats()))
            await self._drain(stop)
        finally:
            reporter.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await reporter
            await self.publisher.stop()

    async def _drain(self, stop: asyncio.Event | None) -> None:
        """Wait for the broker to take what is queued: at most `DRAIN_TIMEOUT_S`, and not
        once ``stop`` is set (Ctrl-C while the broker is away must not wait it out)."""
        emptied = asyncio.ensure_future(self.publisher.outbox.wait_empty())
        stopping = asyncio.ensure_future((stop or asyncio.Event()).wait())  # none: never
        done, pending = await asyncio.wait(
            {emptied, stopping}, timeout=DRAIN_TIMEOUT_S,
            return_when=asyncio.FIRST_COMPLETED,
        )  # fmt: skip
        for task in pending:
            task.cancel()
        await asyncio.gather(*pending, return_exceptions=True)
        if stopping in done and len(self.publisher.outbox):
            self.interrupted = True
            log.warning("interrupted: %d message(s) not taken by the broker",
                        len(self.publisher.outbox))
        elif not done:
            log.warning("%d message(s) not taken by the broker within %.0f s",
                        len(self.publisher.outbox), DRAIN_TIMEOUT_S)

    async def _report_health(self) -> None:
        if self.health is None:
            return
        while True:
            await asyncio.sleep(health_sleep_s(self.health_interval_s))
            self.publisher.publish_health(self.health(self.publisher.stats()))


class JsonlSink:
    """One JSON payload per line, exactly the bytes `run` would publish.

    A pose line is a pose payload (it has the key ``"object"``), a point line
    a point payload (key ``"name"``); both validate with `wmps_acq.payloads`.
    Lines are written on a worker thread (no disk I/O on the event loop).
    """

    def __init__(self, file: IO[bytes]) -> None:
        self._file = file
        self.lines = 0

    async def emit(self, messages: Sequence[Encoded]) -> None:
        lines = [m.payload for m in messages]
        if lines:
            await asyncio.to_thread(self._write, lines)

    def _write(self, lines: list[bytes]) -> None:
        self._file.write(b"".join(line + b"\n" for line in lines))
        self.lines += len(lines)


@dataclass(frozen=True)
class ReplaySummary:
    """What one replay did."""

    run_id: str
    arrivals: int
    frames: int
    cycles: int
    poses: int
    points: int
    recorded_s: float
    wall_s: float
    truncated: bool
    #: What was skipped as damaged inside the file, or why reading stopped early; None:
    #: neither.
    damage: str | None
    interrupted: bool
    stage_errors: int
    #: What the live service would have logged as warnings of its data (`FitWarnings`:
    #: the static fits' variance factors and transmitters' misfit), as of the end.
    warnings: tuple[str, ...] = ()


class Replay:
    """One replay of ``path`` through a fresh `Pipeline` of ``config`` into ``sink``."""

    def __init__(
        self,
        config: ServiceConfig,
        path: str | Path,
        sink: PayloadSink,
        *,
        speed: float = 0.0,
        progress: Progress | None = None,
        run_id: str | None = None,
    ) -> None:
        self.path = Path(path)
        self.run_id = run_id or new_run_id()
        self.transport = ReplayTransport(self.path, speed)
        self.pipeline = Pipeline(config, self.run_id, live_host_times=False)  # recorded times
        self.sink = sink
        self.progress = progress
        self._queue: asyncio.Queue[list[CycleFrame] | None] = asyncio.Queue(SOLVE_QUEUE_BATCHES)
        self.solver = ThreadSolver(self.pipeline)
        self._file_bytes = 1
        self._bytes_read = 0
        self._first_s: float | None = None
        self._last_s: float | None = None
        self.cycles = 0
        self.poses = 0
        self.points = 0
        self.faults = StageFaults()
        self._started = time.monotonic()

    async def run(self, stop: asyncio.Event | None = None) -> ReplaySummary:
        """Replay to the end (or until ``stop`` is set); raises `RecordingError` when
        the file is not a readable recording."""
        started = self._started = time.monotonic()
        stop = stop if stop is not None else asyncio.Event()
        interrupted = False
        try:
            self._file_bytes = max(1, (await asyncio.to_thread(self.path.stat)).st_size)
        except OSError as exc:
            raise RecordingError(f"cannot read recording {self.path}: {exc}") from exc
        try:
            async with self.transport, asyncio.TaskGroup() as group:
                reader = group.create_task(self._read(), name="replay-reader")
                solver = group.create_task(self._solve(), name="replay-solver")
                stopper = group.create_task(stop.wait(), name="replay-stop")
                done, _ = await asyncio.wait(
                    {solver, stopper}, return_when=asyncio.FIRST_COMPLETED
                )
                interrupted = stopper in done and not solver.done()
                for task in (reader, solver, stopper):
                    task.cancel()
        finally:
            await self.solver.stop()
        summary = ReplaySummary(
            run_id=self.run_id,
            arrivals=self.transport.arrivals,
            frames=self.transport.frames,
            cycles=self.cycles,
            poses=self.poses,
            points=self.points,
            recorded_s=self._recorded_s(),
            wall_s=time.monotonic() - started,
            truncated=self.transport.truncated,
            damage=self.transport.error,
            interrupted=interrupted,
            stage_errors=self.faults.total,
            warnings=tuple(FitWarnings().check(self.solver.stats())),
        )
        if self.progress is not None:
            self.progress.done(self._status(1.0 if not interrupted else None) + " - "
                               + ("interrupted" if interrupted else "done"))
        return summary

    def health(self, publisher: PublisherStats | None = None) -> HealthPayload:
        """The replay's health report, composed as the live service's."""
        return compose_health(
            run_id=self.run_id,
            uptime_s=time.monotonic() - self._started,
            transports=[self.transport],
            assembler=self.pipeline.assembler.stats,
            engine=self.solver.stats(),
            publisher=publisher,
            queue_drops={},
            stage_errors=self.faults.by_stage,
        )

    def _recorded_s(self) -> float:
        if self._first_s is None or self._last_s is None:
            return 0.0
        return self._last_s - self._first_s

    async def _read(self) -> None:
        # damaged stretches inside the file are skipped by the reader (the transport keeps
        # what was skipped in `error`); a read error ends the iteration, and what preceded
        # it is replayed and flushed as usual
        async for arrival in self.transport:
            if self._first_s is None:
                self._first_s = arrival.host_time_s
            self._last_s = arrival.host_time_s
            self._bytes_read += sum(_RECORD_OVERHEAD + len(f) for f in arrival.frames)
            try:
                cycles = self.pipeline.ingest(arrival)
            except Exception as exc:  # as live: one arrival's bug does not end the replay
                self.faults.record("replay input", "an arrival could not be processed", exc)
                continue
            if cycles:
                await self._queue.put(cycles)
            if self.progress is not None:
                self.progress.update(self._status(None))
        await self._queue.put(self.pipeline.flush())
        await self._queue.put(None)

    async def _solve(self) -> None:
        ended = False
        while not ended:
            batch: list[CycleFrame] = []
            item = await self._queue.get()
            while True:
                if item is None:
                    ended = True
                    break
                batch += item
                try:
                    item = self._queue.get_nowait()
                except asyncio.QueueEmpty:
                    break
            if not batch:
                continue
            self.cycles += len(batch)
            try:
                solved = await self.solver.solve(batch)
            except SolverError as exc:  # as live: counted, the next batch is solved as usual
                self.faults.record("solver", f"solving a batch of {len(batch)} cycles failed", exc)
                continue
            poses = sum(m.kind == "pose" for m in solved.messages)
            self.poses += poses
            self.points += len(solved.messages) - poses
            await self.sink.emit(solved.messages)

    def _status(self, fraction: float | None) -> str:
        if fraction is None:
            fraction = min(1.0, self._bytes_read / self._file_bytes)
        return (
            f"{100.0 * fraction:5.1f} %, {self._recorded_s():.1f} s recorded, "
            f"{self.transport.frames} frames, {self.poses} poses, {self.points} points"
        )
