"""Where the numerical half of the pipeline runs: worker processes, or a thread.

The event loop reads the datagrams, runs the deadlines and writes MQTT; it must
stay responsive. Solving is numerical Python: on a thread it shares the one
interpreter lock with the loop, so under load the two take turns on one core,
the loop is starved and the kernel drops datagrams. A worker *process* solves
on a core of its own and leaves the loop nothing but ingest and publishing.

Each solver owns a fixed set of objects (round robin in configuration order,
`assign_objects`): an object's cycles are solved in order by the one engine
that holds its tracking state. A batch comes back as payloads already encoded
(the JSON is built in the solver, off the loop), stamped with the time they
were built, with the solver's engine counters.

`ProcessSolver` is the default (``[solver] workers = N >= 1``); `ThreadSolver`
(``workers = 0``) is the same interface in the service's own process, for a
one-core machine or a debugger.
"""

from __future__ import annotations

import asyncio
import contextlib
import copy
import functools
import gc
import logging
import os
import queue
import socket
import sys
import threading
import time
import traceback
from collections.abc import Callable, Sequence
from concurrent.futures import Future
from dataclasses import dataclass, field, fields, replace
from multiprocessing.connection import Connection
from typing import Any, Literal, Protocol, TypeVar

from wmps_acq.assembler import CycleFrame
from wmps_acq.config import ServiceConfig
from wmps_acq.engine.pose_engine import LATEST, EngineStats
from wmps_acq.errors import SolverError
from wmps_acq.service.pipeline import Pipeline
from wmps_acq.service.worker_pipe import read_message, write_message

log = logging.getLogger(__name__)

T = TypeVar("T")

#: Longest wait for a new worker process to import and build its engine.
START_TIMEOUT_S = 120.0
#: Longest wait for an idle worker to exit after it was told to stop (then it is killed).
#: An idle worker exits within milliseconds of the message; one that does not read it (a
#: stopped process) holds the stop this long. Workers stop together (`stop_solvers`), and
#: alongside the MQTT publisher's stop (5 s at most): the whole shutdown stays within
#: systemd's TimeoutStopSec=10 (deploy/wmps-acq.service) in every state.
STOP_TIMEOUT_S = 2.0
#: Longest wait for a worker to be gone after SIGKILL; beyond, it is left to the kernel (a
#: process in uninterruptible sleep) rather than holding the service's exit.
KILL_WAIT_S = 1.0
#: Cycles handed to a solver at once at most. The batch is pickled and written to the
#: worker on the event loop: a backlog of 1,376 large-load cycles (a worker's restart, two
#: seconds of the large load) took 27 ms to pickle alone (11.6 MB). 64 of them take ~1.3 ms,
#: and each batch's own cost (a round trip, a first cycle solved with cold caches) is then
#: shared by enough cycles not to matter. A solver thread takes no longer batches either
#: (`ThreadSolver`): a stop waits for the one in progress.
SOLVE_BATCH_LIMIT = 64
#: Bytes of the worker's replies buffered before the pipe is read on: a batch's reply
#: (64 encoded poses at most) fits, so it is taken in one go.
PIPE_LIMIT = 1 << 20


class NotHandedOverError(SolverError):
    """A batch was not solved because the worker was gone before it was handed over
    (never written to it): it can go to the worker's replacement, nothing of it is lost."""


@dataclass(frozen=True, slots=True)
class Encoded:
    """One payload ready for MQTT, from cycle ``cycle`` of ``name``, numbered ``seq``;
    ``built_s`` is `time.monotonic()` when it was made (CLOCK_MONOTONIC: one clock for
    every process)."""

    kind: Literal["pose", "point"]
    name: str
    cycle: int
    seq: int
    payload: bytes
    built_s: float


@dataclass(frozen=True, slots=True)
class SolvedBatch:
    """What one batch of cycles gave, in cycle order, and the engine's counters after it."""

    messages: list[Encoded]
    stats: EngineStats
    started_s: float
    #: Cycles whose solve raised (a bug; the batch's others are solved as usual), and the
    #: first one's traceback.
    failed: int = 0
    failure: str = ""


def solve_batch(pipeline: Pipeline, cycles: Sequence[CycleFrame]) -> SolvedBatch:
    """Solve and encode ``cycles`` in order (the same for a thread and a worker process).

    The stats are the engine's live object: a thread copies them, a process pickles them.
    """
    started = time.monotonic()
    out: list[Encoded] = []
    failed, failure = 0, ""
    for cycle in cycles:
        try:
            published = pipeline.solve((cycle,))
        except Exception:  # one cycle's bug: the cycles solved before it still go out
            failed += 1
            failure = failure or traceback.format_exc()
            continue
        built = time.monotonic()
        i = cycle.index
        out += [
            Encoded("pose", p.object, i, p.seq, p.to_json(), built) for p in published.poses
        ]
        out += [
            Encoded("point", p.name, i, p.seq, p.to_json(), built) for p in published.points
        ]
    return SolvedBatch(out, pipeline.engine.stats, started, failed, failure)


def assign_objects(names: Sequence[str], solvers: int) -> list[frozenset[str]]:
    """Objects and points per solver, round robin (each solver gets at least one when
    there are enough names; a solver may own none when there are more solvers)."""
    return [frozenset(names[k::solvers]) for k in range(solvers)]


def merge_stats(parts: Sequence[EngineStats]) -> EngineStats:
    """One set of engine counters from solvers that own disjoint objects, or from a
    solver's ended workers and its current one (in that order): counts add, and of the
    latest values (fields marked `LATEST`) the later part's wins."""
    out = EngineStats()
    for part in parts:
        for f in fields(EngineStats):
            value = getattr(part, f.name)
            if f.metadata == LATEST:
                getattr(out, f.name).update(value)
            elif isinstance(value, dict):
                merged: dict[str, int] = getattr(out, f.name)
                for key, n in value.items():
                    merged[key] = merged.get(key, 0) + n
            else:
                setattr(out, f.name, getattr(out, f.name) + value)
    return out


class Solver(Protocol):
    """A solver of some objects' cycles; one batch at a time, results in cycle order."""

    @property
    def busy_since(self) -> float | None:
        """`time.monotonic()` when the batch in progress was handed over (None: idle)."""

    @property
    def restarts(self) -> int:
        """Times the solver had to be replaced (a worker process that died)."""

    async def start(self) -> None:
        """Get ready to solve; raises `SolverError` when that is impossible."""

    async def solve(self, cycles: list[CycleFrame]) -> SolvedBatch:
        """Solve one batch; raises `SolverError` if solving it failed or the solver died
        (a dead worker is then replaced)."""

    def stats(self) -> EngineStats:
        """The engine counters after the last batch."""

    async def stop(self) -> None:
        """Release the thread or process."""


@dataclass
class _SolverState:
    since: float | None = None
    restarts: int = 0
    stats: EngineStats = field(default_factory=EngineStats)


class _SolverThread:
    """One daemon thread that runs the calls handed to it, one at a time, in order.

    Not a `ThreadPoolExecutor`: its threads are joined when the interpreter exits, so a
    solve that does not end (a bug, a debugger) would hold the service's exit after a
    stop for as long, past systemd's TimeoutStopSec. What this thread is doing when the
    process exits is of no use to anyone (the caller gave up on it), so it is not
    waited for."""

    def __init__(self, name: str) -> None:
        self._calls: queue.SimpleQueue[tuple[Future[Any], Callable[[], Any]] | None] = (
            queue.SimpleQueue()
        )
        self._thread = threading.Thread(target=self._serve, name=name, daemon=True)
        self._closed = False

    def submit(self, call: Callable[[], T]) -> Future[T]:
        if self._closed:
            raise RuntimeError("the solver thread was stopped")
        future: Future[T] = Future()
        self._calls.put((future, call))
        if self._thread.ident is None:
            self._thread.start()  # on first use: a solver never used leaves no thread
        return future

    @property
    def closed(self) -> bool:
        return self._closed

    def close(self) -> None:
        """No more calls; the one in progress (if any) runs to its end."""
        if not self._closed:
            self._closed = True
            self._calls.put(None)

    def join(self, timeout_s: float) -> bool:
        """Wait up to ``timeout_s`` for the thread to end (True: it ended, or never ran)."""
        if self._thread.ident is None:
            return True
        self._thread.join(timeout_s)
        return not self._thread.is_alive()

    def _serve(self) -> None:
        while (item := self._calls.get()) is not None:
            future, call = item
            if not future.set_running_or_notify_cancel():  # its caller gave up first
                continue
            try:
                result = call()
            except BaseException as exc:  # handed to the caller, as an executor does
                future.set_exception(exc)
            else:
                future.set_result(result)
            del future, call, item  # not kept alive while the thread waits


class ThreadSolver:
    """Solving on one thread of the service's process (``[solver] workers = 0``).

    A batch longer than `SOLVE_BATCH_LIMIT` (a replay hands over whatever has queued,
    hundreds of cycles) is solved that many cycles at a time, so a stop, which cannot
    interrupt a thread, waits for one such part at most, not for the whole batch."""

    def __init__(self, pipeline: Pipeline) -> None:
        self._pipeline = pipeline
        self._thread = _SolverThread("wmps-solver")
        self._state = _SolverState()

    @property
    def busy_since(self) -> float | None:
        return self._state.since

    @property
    def restarts(self) -> int:
        return 0

    async def start(self) -> None:
        return None

    async def solve(self, cycles: list[CycleFrame]) -> SolvedBatch:
        parts: list[SolvedBatch] = []
        try:
            for first in range(0, max(1, len(cycles)), SOLVE_BATCH_LIMIT):
                part = cycles[first : first + SOLVE_BATCH_LIMIT]
                self._state.since = time.monotonic()
                future = self._thread.submit(functools.partial(self._solve, part))
                parts.append(await asyncio.wrap_future(future))
        except Exception as exc:  # as a worker process reports it: the caller goes on
            raise SolverError(f"solving failed: {exc!r}") from exc
        finally:
            self._state.since = None
        batch = _joined(parts)
        self._state.stats = batch.stats
        return batch

    def _solve(self, cycles: list[CycleFrame]) -> SolvedBatch:
        batch = solve_batch(self._pipeline, cycles)
        # a snapshot taken on the solver thread: health reads it from the loop
        return replace(batch, stats=copy.deepcopy(batch.stats))

    def stats(self) -> EngineStats:
        return self._state.stats

    async def stop(self) -> None:
        """Release the thread, never blocking the event loop: the part of a batch still
        being solved (its caller gave up on it) gets `STOP_TIMEOUT_S` to end, and is
        then left to end by itself (a daemon thread: it does not hold the exit). Once:
        a second call returns at once."""
        if self._thread.closed:
            return
        self._thread.close()
        if not await asyncio.to_thread(self._thread.join, STOP_TIMEOUT_S):
            log.warning(
                "the solver thread is still solving %g s after the stop: left to end by "
                "itself (it does not hold the exit)",
                STOP_TIMEOUT_S,
            )


def _joined(parts: Sequence[SolvedBatch]) -> SolvedBatch:
    """One batch of the parts one was solved in, in order (the counters: the last's)."""
    if len(parts) == 1:
        return parts[0]
    return SolvedBatch(
        [m for part in parts for m in part.messages],
        parts[-1].stats,
        parts[0].started_s,
        sum(part.failed for part in parts),
        next((part.failure for part in parts if part.failure), ""),
    )


class ProcessSolver:
    """Solving in a worker process of its own, talking over a pipe (`worker_pipe`: on the
    event loop, nothing waits for the worker to read or write).

    The worker ignores SIGINT and SIGTERM (a Ctrl-C or systemd's stop reaches
    the whole process group; the service must publish what is solved and its
    offline status first) and exits when the pipe closes, so it never outlives
    the service. A worker that dies is replaced by the caller (`restart`), told
    at once (``on_gone``) when its pipe closes, busy or idle, and so is one that
    does not answer a batch in time (`solve`); its batch in progress and its
    tracking state are lost, which the service counts. A batch it never took
    (written after it was gone, or left unread in the pipe when it died) fails
    with `NotHandedOverError` instead, for its replacement to take. The new
    worker numbers its payloads on from the last one received (`seq` is the
    run's, not the worker's: a subscriber dropping duplicates by
    ``run_id``/``seq`` would otherwise drop its poses), and its counters add
    to those its predecessors reported (health counts the run: a counter that
    fell back to zero would read as a reset, or as negative rates).
    """

    def __init__(
        self,
        config: ServiceConfig,
        run_id: str,
        name: str,
        *,
        on_gone: Callable[[], None] | None = None,
    ) -> None:
        """``on_gone`` is called (on the loop) when the worker closes its end of the pipe
        of its own accord (it died, or exited): `broken` is then True, busy or idle."""
        self._config = config
        self._run_id = run_id
        self.name = name
        self._on_gone = on_gone
        #: Why the worker is `broken` (a closed pipe, no answer in time).
        self._gone = SolverError(f"{name}: the worker is gone")
        self._state = _SolverState()
        self._process: asyncio.subprocess.Process | None = None
        self._writer: asyncio.StreamWriter | None = None
        #: Reads the worker's replies, each to the request waiting for it.
        self._receiver: asyncio.Task[None] | None = None
        self._reply: asyncio.Future[object] | None = None
        #: Requests written to the worker and not answered yet (its configuration's too):
        #: a worker stopped with one of them is killed at once, its answer of no use.
        self._unanswered = 0
        self._broken = False
        #: Per object or point, the seq of the next payload (one past the last received).
        self._next_seq: dict[str, int] = {}
        #: The counters the workers that ended had reported.
        self._ended_stats = EngineStats()

    @property
    def busy_since(self) -> float | None:
        return self._state.since

    @property
    def restarts(self) -> int:
        return self._state.restarts

    @property
    def pid(self) -> int | None:
        """The worker's process id (None before start)."""
        return None if self._process is None else self._process.pid

    @property
    def broken(self) -> bool:
        """The worker is gone (its pipe closed) or hung: `restart` must replace it."""
        return self._broken

    @property
    def gone_error(self) -> SolverError:
        """What made the worker `broken` (the last time it was)."""
        return self._gone

    async def start(self) -> None:
        # A fresh interpreter (`python -m`), not multiprocessing: nothing of the caller's
        # state is inherited (threads, the loop, sockets), and the caller's main module is
        # not re-imported (which would demand an ``if __name__ == "__main__"`` guard of it).
        parent, child = socket.socketpair()
        try:
            with child:
                self._process = await asyncio.create_subprocess_exec(
                    sys.executable, "-m", "wmps_acq.service.solver_worker", str(child.fileno()),
                    pass_fds=(child.fileno(),), stdin=asyncio.subprocess.DEVNULL,
                )  # fmt: skip
        except OSError as exc:  # the fork refused (EAGAIN, ENOMEM), the interpreter gone
            parent.close()
            raise SolverError(f"{self.name}: cannot start a worker process: {exc}") from exc
        except BaseException:
            parent.close()
            raise
        try:
            reply = await self._handshake(parent)
        except TimeoutError as exc:
            await self._shutdown(kill=True)
            raise SolverError(f"{self.name}: no answer within {START_TIMEOUT_S:g} s") from exc
        except OSError as exc:
            await self._shutdown(kill=True)
            raise SolverError(f"{self.name}: cannot talk to the worker: {exc}") from exc
        except BaseException:
            # cancelled (a stop during start-up) or failed: a worker still starting is of
            # no use, and may take seconds more to import; killed at once, not waited for
            await self._shutdown(kill=True)
            raise
        if reply != _READY:
            await self._shutdown()
            raise SolverError(f"{self.name}: did not start: {reply}")

    async def _handshake(self, parent: socket.socket) -> object:
        """Connect to the new worker over ``parent`` and send it the configuration; its
        answer (`_READY`, or why it cannot start)."""
        try:
            reader, self._writer = await asyncio.open_unix_connection(
                sock=parent, limit=PIPE_LIMIT
            )
        except BaseException:
            parent.close()
            raise
        self._broken = False
        self._unanswered = 0
        self._receiver = asyncio.create_task(self._receive(reader), name=f"{self.name}-replies")
        async with asyncio.timeout(START_TIMEOUT_S):
            return await self._request((self._config, self._run_id, dict(self._next_seq)))

    async def restart(self) -> None:
        """Replace a worker that died, or hangs, by a new one. It is killed first: a hung
        worker would not read a stop message, nor exit by itself. Called again after a
        start that failed, it only tries the start again; `restarts` counts the ones
        that succeeded."""
        if self._process is not None:
            code = await self._shutdown(kill=True)
            log.warning("%s: the worker ended (%s); starting a new one", self.name, _exit(code))
            self._ended_stats, self._state.stats = self.stats(), EngineStats()
        await self.start()
        self._state.restarts += 1

    async def solve(self, cycles: list[CycleFrame]) -> SolvedBatch:
        """Solve one batch; a worker that has not answered within ``[solver]
        batch_timeout_s`` is taken for hung (a solve that never ends, a stopped process):
        the batch fails and the worker is `broken`, so the caller replaces it."""
        self._state.since = time.monotonic()
        timeout_s = self._config.solver.batch_timeout_s
        try:
            async with asyncio.timeout(timeout_s):
                reply = await self._request(cycles)
        except TimeoutError:
            self._broken = True
            self._gone = SolverError(
                f"{self.name}: no answer to a batch of {len(cycles)} cycle(s) within "
                f"{timeout_s:g} s ([solver] batch_timeout_s): the worker is taken for hung"
            )
            raise self._gone from None
        finally:
            self._state.since = None
        if isinstance(reply, _Failed):
            raise SolverError(f"{self.name}: solving failed:\n{reply.trace}")
        assert isinstance(reply, SolvedBatch)
        self._state.stats = reply.stats
        for message in reply.messages:
            self._next_seq[message.name] = message.seq + 1
        return reply

    def stats(self) -> EngineStats:
        return merge_stats([self._ended_stats, self._state.stats])

    async def stop(self) -> None:
        """Stop the worker: told to stop when idle, killed at once when it still has a
        batch (or its start) in hand: what it would answer can no longer be published
        (the caller has given up on it). Within `STOP_TIMEOUT_S` + `KILL_WAIT_S`."""
        await self._shutdown()

    async def _shutdown(self, *, kill: bool = False) -> int | None:
        """Stop the worker (killed after `STOP_TIMEOUT_S`, or at once with ``kill`` or when
        a request is unanswered); its exit status, None if none ran (or if it had not
        ended `KILL_WAIT_S` after SIGKILL)."""
        writer, receiver, process = self._writer, self._receiver, self._process
        self._writer = self._receiver = self._process = None
        kill = kill or self._unanswered > 0
        self._unanswered = 0
        if receiver is not None:
            receiver.cancel()
        if writer is not None:
            if kill:
                writer.transport.abort()  # a hung worker would never take what is queued
            else:
                write_message(writer, _STOP)
                writer.close()  # after what is queued has gone out
        self._fail(SolverError(f"{self.name}: stopped"))
        if process is None:
            return None
        if not kill:
            try:
                async with asyncio.timeout(STOP_TIMEOUT_S):
                    return await process.wait()
            except TimeoutError:
                log.warning("%s did not exit within %g s: killed", self.name, STOP_TIMEOUT_S)
        with contextlib.suppress(ProcessLookupError):  # it has exited already
            process.kill()
        try:
            async with asyncio.timeout(KILL_WAIT_S):
                return await process.wait()
        except TimeoutError:
            log.error(
                "%s (pid %d) still there %g s after SIGKILL: left to the kernel",
                self.name, process.pid, KILL_WAIT_S,
            )  # fmt: skip
            return None

    async def _request(self, message: object) -> object:
        """Send ``message`` (a batch, or at start the configuration) and await the reply."""
        writer = self._writer
        if writer is None:
            raise NotHandedOverError(f"{self.name}: not running")
        if self._broken:  # its end of the pipe closed (`_receive`): no reply will come
            raise NotHandedOverError(f"{self.name}: the worker is gone (before the request)")
        # made before the write: the reply may be read before `drain` returns
        reply = self._reply = asyncio.get_running_loop().create_future()
        try:
            sent_before = writer.transport.get_write_buffer_size() == 0
            write_message(writer, message)
            if sent_before and writer.transport.is_closing():
                # The send failed at once (EPIPE: the worker's end closed, its EOF not read
                # yet): none of the message reached it, which the replacement can take.
                self._broken = True
                self._gone = SolverError(f"{self.name}: the worker closed its pipe")
                raise NotHandedOverError(f"{self.name}: the worker is gone (at the request)")
            self._unanswered += 1
            await writer.drain()  # a worker that stopped reading holds this, not the loop
            return await reply
        except OSError as exc:  # the worker is gone (a broken pipe, a reset)
            self._broken = True
            self._gone = SolverError(f"{self.name}: the worker is gone ({exc})")
            raise self._gone from exc
        finally:
            if not reply.done():  # cancelled (a timeout) before the reply came
                reply.cancel()

    async def _receive(self, reader: asyncio.StreamReader) -> None:
        """Hand each reply to the request waiting for it, until the worker closes its end."""
        try:
            while True:
                message = await read_message(reader)
                self._unanswered = max(0, self._unanswered - 1)
                if self._reply is not None and not self._reply.done():
                    self._reply.set_result(message)
        except (asyncio.IncompleteReadError, OSError) as exc:
            self._broken = True
            self._gone = SolverError(f"{self.name}: the worker closed its pipe")
            if isinstance(exc, ConnectionResetError):
                # Linux resets a unix socket closed with data unread: the worker died with
                # (part of) the request still queued, so it never had it whole
                self._fail(NotHandedOverError(f"{self.name}: the worker died before it read"))
            else:
                self._fail(self._gone)
            if self._on_gone is not None:
                self._on_gone()

    def _fail(self, error: SolverError) -> None:
        if self._reply is not None and not self._reply.done():
            self._reply.set_exception(error)


async def stop_solvers(solvers: Sequence[Solver]) -> None:
    """Stop every solver at once, under one deadline (`ProcessSolver.stop`: at most
    `STOP_TIMEOUT_S` + `KILL_WAIT_S` in all, however many workers, where one after another
    they took that each); a stop that fails is logged, the others go on."""
    results = await asyncio.gather(*(solver.stop() for solver in solvers), return_exceptions=True)
    for result in results:
        if isinstance(result, Exception):
            log.error("stopping a solver failed", exc_info=result)


def _exit(code: int | None) -> str:
    if code is None:
        return "never started"
    return f"killed by signal {-code}" if code < 0 else f"exit status {code}"


_READY = "ready"
_STOP = None


@dataclass(frozen=True, slots=True)
class _Failed:
    trace: str


def yield_to_event_loop() -> None:
    """Put this process under Linux's ``SCHED_BATCH`` policy (where there is one).

    The service's write of a batch to the pipe wakes this worker, and Linux places a
    task woken that way on the writer's CPU and lets it preempt the writer at once
    (a synchronous wake-up: it assumes the writer is about to wait). The writer is the
    event loop, which does not wait: measured at the small load, it lost its CPU inside
    that write for the whole of the batch's solve, 2.3-2.5 ms at the median, 8 % of the
    time in all, while the other core idled or ran something else. A ``SCHED_BATCH``
    task is never allowed to preempt on wake-up, so the worker takes a free core (or
    waits for the loop's slice to end) instead: the write took 0.22-0.24 ms at the
    median. The worker's share of the CPU is unchanged (same nice value), and no
    privilege is needed to choose this policy.
    """
    policy = getattr(os, "SCHED_BATCH", None)
    if policy is not None:
        # a kernel or sandbox that refuses it leaves the default policy, which still works
        with contextlib.suppress(OSError):
            os.sched_setscheduler(0, policy, os.sched_param(0))


def serve(conn: Connection) -> None:
    """Worker process main: the configuration (with the run's id and where its numbering
    stands) first, then solve each batch received, until the pipe closes or says stop.

    The worker yields its CPU to the event loop on wake-ups (`yield_to_event_loop`); its
    entry point (`solver_worker`) has made it ignore the stop signals."""
    yield_to_event_loop()
    try:
        config, run_id, first_seq = conn.recv()
        pipeline = Pipeline(config, run_id, first_seq, live_host_times=True)
    except (EOFError, OSError):
        return
    except Exception:  # a configuration this process cannot build: the service says why
        conn.send(traceback.format_exc())
        return
    gc.freeze()  # the modules and the engine live as long as the worker (see Service)
    conn.send(_READY)
    while True:
        try:
            cycles = conn.recv()
        except (EOFError, OSError):
            return
        if cycles is _STOP:
            return
        try:
            reply: SolvedBatch | _Failed = solve_batch(pipeline, cycles)
        except Exception:  # reported to the service, which logs it; the worker goes on
            reply = _Failed(traceback.format_exc())
        try:
            conn.send(reply)
        except OSError:
            return
