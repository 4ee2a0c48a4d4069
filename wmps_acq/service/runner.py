"""The live service: transports, the solver pool, MQTT, health and systemd, wired.

Task ownership (`Service.run` owns them all; each is cancelled and awaited there):

* from the moment the inputs are open, while the solver workers still start
  (seconds: their imports), acquisition: one reader per transport: arrival ->
  `Pipeline.ingest` (cheap) -> the solve queue of the solver that owns the
  cycle's object; and the deadline ticker: `Pipeline.tick` on the host clock,
  so a lost packet never stalls a cycle for longer than the deadline;
* once the solvers run, the children of one `asyncio.TaskGroup`, cancelled
  together: one feeder per solver (`solving`: a worker process each, or one
  thread): takes the cycles queued for it (all of them, up to
  `SOLVE_BATCH_LIMIT`), has them solved off the loop and publishes the encoded
  payloads; a solver owns its objects, so each object's cycles stay in order
  and its tracking state has one owner; health reports and the systemd watchdog.

The MQTT publisher runs its own connection task (`MqttPublisher`). A failure in
one stage (one arrival, one tick, one batch, one report) is counted and logged
once per kind (`StageFaults`), never allowed to stop acquisition; an input whose
transport ended withholds the watchdog.
"""

from __future__ import annotations

import asyncio
import contextlib
import gc
import logging
import time
from collections import deque
from collections.abc import Callable, Mapping
from typing import Any, TypeGuard

from drivers.base import Transport
from wmps_acq.assembler import AssemblerStats, CycleFrame
from wmps_acq.config import ServiceConfig
from wmps_acq.engine.pose_engine import EngineStats
from wmps_acq.errors import SolverError
from wmps_acq.payloads import HealthPayload, new_run_id
from wmps_acq.protocol.stats import ProcessorClaims
from wmps_acq.publish import MqttPublisher
from wmps_acq.sdnotify import SdNotifier, watchdog_interval_s
from wmps_acq.service.discard_warnings import DiscardWarnings, processor_sweeps
from wmps_acq.service.faults import StageFaults
from wmps_acq.service.health import (
    FitWarnings,
    PeriodJitterCheck,
    compose_health,
    health_sleep_s,
)
from wmps_acq.service.inputs import transport_for
from wmps_acq.service.pipeline import Pipeline
from wmps_acq.service.solving import (
    SOLVE_BATCH_LIMIT,
    NotHandedOverError,
    ProcessSolver,
    Solver,
    ThreadSolver,
    assign_objects,
    merge_stats,
    stop_solvers,
)

log = logging.getLogger(__name__)

#: Cycles waiting for one solver at most; beyond, the oldest are dropped and counted
#: (a solver that cannot keep up must not eat the machine's memory).
SOLVE_QUEUE_LIMIT = 4096
#: Pause before another attempt to replace a solver worker that could not be started,
#: doubled after each failed attempt up to `RESTART_BACKOFF_MAX_S` (a fork the kernel
#: refuses, or an interpreter gone with a package upgrade, is not repaired in a second).
RESTART_BACKOFF_S = 1.0
RESTART_BACKOFF_MAX_S = 30.0
#: The deadline ticker runs this many times per assembler deadline.
TICKS_PER_DEADLINE = 4


class Service:
    """One run of the acquisition service (`wmps-acq run`)."""

    def __init__(
        self,
        config: ServiceConfig,
        *,
        transports: list[Transport] | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.config = config
        self.run_id = new_run_id()
        self.pipeline = Pipeline(config, self.run_id, live_host_times=True)
        self.transports = (
            transports if transports is not None else [transport_for(c) for c in config.inputs]
        )
        # One holder per processor id across every input, not per input: an id sent on
        # two serial ports (one stream each), or on a port and by a UDP sender, is caught.
        claims = ProcessorClaims()
        for transport in self.transports:
            transport.accounting.claims = claims
        self.publisher = MqttPublisher(config.mqtt, self.run_id)
        self._clock = clock
        self._notifier = SdNotifier()
        self._started = clock()
        names = [o.name for o in config.objects] + [p.name for p in config.points]
        solvers = config.solver_processes or 1
        self._queues: list[deque[CycleFrame]] = [deque() for _ in range(solvers)]
        #: Set when solver k has something to do: cycles queued, or its worker gone.
        self._queued = [asyncio.Event() for _ in range(solvers)]
        self.solvers: list[Solver] = (
            [
                # a worker that dies is replaced at once, not when the next batch finds it
                ProcessSolver(config, self.run_id, f"wmps-solver-{k}", on_gone=queued.set)
                for k, queued in enumerate(self._queued)
            ]
            if config.solver_processes
            else [ThreadSolver(self.pipeline)]
        )
        owned = assign_objects(names, len(self.solvers))
        self._owner = {name: k for k, group in enumerate(owned) for name in group}
        self.queue_drops: dict[str, int] = {"solver": 0}
        self.faults = StageFaults()
        #: Names of the inputs whose transport stopped delivering (ended or failed).
        self.ended_inputs: set[str] = set()
        #: Solver workers that died and whose replacement has failed to start so far.
        self.unreplaced_solvers: set[str] = set()
        stated = config.solver.period_jitter_ppm
        #: None with "auto": the solvers take the measured jitter, nothing to check
        self._jitter_check = None if stated == "auto" else PeriodJitterCheck(stated)
        self._fit_warnings = FitWarnings()
        self._discards = DiscardWarnings(config, self._started)
        #: Set once every input is open and the publisher task runs (READY=1 was sent).
        self.ready = asyncio.Event()

    async def run(self, stop: asyncio.Event) -> None:
        """Run until ``stop`` is set; then publish offline and disconnect.

        Raises `TransportError` (before READY) when an input cannot be opened, and
        `SolverError` when a solver cannot be started. A stop during start-up ends it at
        once (the solver workers still starting are killed), without READY.

        The stop takes the publisher's budget (`MqttPublisher.stop`, 5 s) at most: the
        solvers stop meanwhile, all at once (`stop_solvers`, 3 s at most), for what they
        would still solve can no longer be published (the feeders are cancelled first).
        """
        try:
            async with contextlib.AsyncExitStack() as stack:
                stack.push_async_callback(stop_solvers, self.solvers)  # a failed start too
                for transport in self.transports:
                    await stack.enter_async_context(transport)
                # Acquiring from here on: a worker takes seconds to start (its imports),
                # and what arrives meanwhile is assembled and queued for it (bounded), not
                # left unread (UDP sent before the socket was bound is lost).
                acquiring = self._acquire()
                stack.push_async_callback(_cancelled, acquiring)
                log.info(
                    "wmps-acq reading %s; starting %d solver(s)",
                    ", ".join(t.name for t in self.transports), len(self.solvers),
                )
                started = await self._start_solvers(stop)
                if not started or stop.is_set():  # nothing published yet: nothing to undo
                    log.info("wmps-acq stopped during start-up (run_id %s)", self.run_id)
                    self._notifier.stopping()
                    return
                self.publisher.start()
                try:
                    await self._serve(stop)
                finally:
                    log.info("wmps-acq stopping (run_id %s): offline, disconnect", self.run_id)
                    self._notifier.stopping()
                    await _cancelled(acquiring)
                    await self._stop()
                    log.info("wmps-acq stopped: %s", self.publisher.stats().model_dump_json())
        finally:
            self._notifier.close()

    def _acquire(self) -> list[asyncio.Task[None]]:
        """Start the readers (one per input) and the deadline ticker; their exceptions are
        counted where they happen (`StageFaults`), so none of them ends by raising."""
        tasks = [
            asyncio.create_task(self._read(t), name=f"read:{t.name}") for t in self.transports
        ]
        tasks.append(asyncio.create_task(self._tick(), name="deadline-ticker"))
        return tasks

    async def _start_solvers(self, stop: asyncio.Event) -> bool:
        """Start every solver at once (a worker takes seconds to import: one after another,
        12 took 16 s, deaf to a stop meanwhile); False if ``stop`` came first (the starts
        are then cancelled, their workers killed). Raises what the first failed start
        raised, the others cancelled."""
        if stop.is_set():
            return False
        starts = [asyncio.create_task(solver.start()) for solver in self.solvers]
        stopping = asyncio.create_task(stop.wait(), name="stop-during-start-up")
        try:
            pending: set[asyncio.Task[object]] = set(starts)
            while pending:
                done, pending = await asyncio.wait(
                    pending | {stopping}, return_when=asyncio.FIRST_COMPLETED
                )
                if stopping in done:
                    return False
                pending.discard(stopping)
                for task in done:
                    if (error := task.exception()) is not None:
                        raise error
            return True
        finally:
            for task in (*starts, stopping):
                task.cancel()
            await asyncio.gather(*starts, stopping, return_exceptions=True)

    async def _stop(self) -> None:
        """The publisher's stop (flush, offline, disconnect) and the solvers', together."""
        solvers = asyncio.create_task(stop_solvers(self.solvers), name="stop-solvers")
        try:
            await self.publisher.stop()
        finally:
            await solvers

    async def _serve(self, stop: asyncio.Event) -> None:
        """The solvers' feeders, health and the watchdog, until ``stop`` (the readers and
        the ticker run already: `_acquire`)."""
        async with asyncio.TaskGroup() as group:
            tasks = [
                *(
                    group.create_task(self._feed(k), name=f"solver-{k}")
                    for k in range(len(self.solvers))
                ),
                group.create_task(self._health(), name="health"),
                group.create_task(self._watchdog(), name="watchdog"),
            ]
            # What exists now lives as long as the service: keep it out of the collector's
            # full scans (they would otherwise walk it every few seconds under load).
            gc.freeze()
            if not stop.is_set():  # a stop already asked for is no start-up completed
                self._notifier.ready(f"running, run_id {self.run_id}")
                self.ready.set()
                log.info(
                    "wmps-acq running (run_id %s), inputs: %s",
                    self.run_id,
                    ", ".join(t.name for t in self.transports),
                )
            await stop.wait()
            for task in tasks:
                task.cancel()

    # ------------------------------------------------------------------ stages
    def _enqueue(self, cycles: list[CycleFrame]) -> None:
        for cycle in cycles:
            k = self._owner[cycle.object]
            queue = self._queues[k]
            queue.append(cycle)
            if len(queue) > SOLVE_QUEUE_LIMIT:
                queue.popleft()
                self.queue_drops["solver"] += 1
            self._queued[k].set()

    async def _read(self, transport: Transport) -> None:
        stage = f"input {transport.name}"
        try:
            async for arrival in transport:
                try:
                    self._enqueue(self.pipeline.ingest(arrival))
                except Exception as exc:  # a bug in one arrival must not stop acquisition
                    self.faults.record(stage, "an arrival could not be processed", exc)
        except Exception as exc:  # the transport itself failed: the other inputs go on
            self.faults.record(stage, "the transport failed", exc)
        self.ended_inputs.add(transport.name)
        log.error("input %s ended: it receives nothing more (watchdog withheld)", transport.name)

    async def _tick(self) -> None:
        interval = self.config.assembler.deadline_ms / 1000.0 / TICKS_PER_DEADLINE
        while True:
            await asyncio.sleep(interval)
            now = self._clock()
            # Readers woken in this loop iteration run before us after one yield: their
            # arrivals were stamped before `now`, so they must reach the assembler before
            # it closes a cycle at `now` (or a sweep in time would count as late).
            await asyncio.sleep(0)
            try:
                self._enqueue(self.pipeline.tick(now))
            except Exception as exc:  # the next tick closes what this one could not
                self.faults.record("deadline", "closing cycles at their deadline failed", exc)

    async def _feed(self, k: int) -> None:
        """Hand solver ``k`` the cycles queued for it, in order, one batch (of at most
        `SOLVE_BATCH_LIMIT`) at a time; publish. A worker that is gone (its pipe closed,
        `ProcessSolver.broken`) is replaced first, idle or not; a batch it never took
        goes to its replacement."""
        solver, queue, queued = self.solvers[k], self._queues[k], self._queued[k]
        stage = f"solver-{k}"
        while True:
            await queued.wait()
            if _gone(solver):  # died while idle
                self.faults.record(stage, "the solver worker died", solver.gone_error)
                await self._replace(solver, stage)
            if not queue:
                if not _gone(solver):
                    queued.clear()
                continue
            batch = [queue.popleft() for _ in range(min(len(queue), SOLVE_BATCH_LIMIT))]
            if not queue:
                queued.clear()
            try:
                solved = await solver.solve(batch)
            except NotHandedOverError as exc:  # gone before it took the batch: nothing lost
                self._requeue(k, batch)
                self.faults.record(stage, "the solver worker died", exc)
                if isinstance(solver, ProcessSolver):
                    await self._replace(solver, stage)
                continue
            except Exception as exc:  # counted and logged; the next batch is solved as usual
                self.faults.record(stage, f"solving a batch of {len(batch)} cycles failed", exc)
                self.queue_drops["solver"] += len(batch)  # lost (and counted)
                if _gone(solver):  # died or hung
                    await self._replace(solver, stage)
                continue
            if solved.failed:  # lost (and counted), the batch's other cycles published
                self.queue_drops["solver"] += solved.failed
                what = f"solving {solved.failed} of a batch's {len(batch)} cycles failed"
                # a key of its own: a cycle's bug is not told apart from a worker's death else
                self.faults.record(f"{stage} cycle", what, SolverError(solved.failure))
            try:
                for message in solved.messages:
                    self.publisher.publish_encoded(message.kind, message.name, message.payload)
            except Exception as exc:
                self.faults.record("publish", "queueing a batch's payloads failed", exc)

    def _requeue(self, k: int, batch: list[CycleFrame]) -> None:
        """Put ``batch`` back at the head of solver ``k``'s queue, in order (beyond
        `SOLVE_QUEUE_LIMIT`, the oldest dropped and counted, as `_enqueue` does)."""
        queue = self._queues[k]
        queue.extendleft(reversed(batch))
        while len(queue) > SOLVE_QUEUE_LIMIT:
            queue.popleft()
            self.queue_drops["solver"] += 1
        self._queued[k].set()

    async def _replace(self, solver: ProcessSolver, stage: str) -> None:
        """A worker died (idle or mid-batch) or hung mid-batch: start a new one.

        A start that fails (any exception: a `SolverError`, or an `OSError` of the fork)
        is counted under ``"<stage> restart"``, logged once per kind, and tried again
        after a backoff that doubles; until one succeeds the watchdog is withheld (a
        restart of the whole service may repair what this one cannot), while the cycles
        queued for the worker wait, bounded (`SOLVE_QUEUE_LIMIT`, the oldest dropped and
        counted).
        """
        backoff_s = RESTART_BACKOFF_S
        failures = 0
        while True:
            try:
                await solver.restart()
            except Exception as exc:
                failures += 1
                self.unreplaced_solvers.add(solver.name)
                self.faults.record(
                    f"{stage} restart", "the solver worker could not be started (retrying)", exc
                )
                await asyncio.sleep(backoff_s)
                backoff_s = min(2.0 * backoff_s, RESTART_BACKOFF_MAX_S)
                continue
            self.unreplaced_solvers.discard(solver.name)
            log.warning(
                "solver worker %s replaced after %d failed start(s) (tracking restarts)",
                solver.name,
                failures,
            )
            return

    @property
    def backlog(self) -> int:
        """Cycles waiting for a solver plus batches being solved (0: all caught up)."""
        busy = sum(solver.busy_since is not None for solver in self.solvers)
        return sum(len(queue) for queue in self._queues) + busy

    def engine_stats(self) -> EngineStats:
        """The pose engine counters of every solver, merged."""
        return merge_stats([solver.stats() for solver in self.solvers])

    async def _health(self) -> None:
        while True:
            await asyncio.sleep(health_sleep_s(self.config.mqtt.health_interval_s))
            try:
                assembler, engine = self.pipeline.assembler.stats, self.engine_stats()
                health = self.health(assembler, engine)
                self._warn_of(assembler, engine, health.inputs)
                self.publisher.publish_health(health)
            except Exception as exc:  # the next report is due in one interval
                self.faults.record("health", "the health report could not be composed", exc)

    def _warn_of(
        self,
        assembler: AssemblerStats,
        engine: EngineStats,
        inputs: Mapping[str, Mapping[str, Any]],
    ) -> None:
        """Log, once each, what the counters say the configuration understates, and what
        they say the service discards wholesale (unknown ids, sources not allowed, a HELLO
        tick rate not the configured one, poses that stay away: `DiscardWarnings`), so
        that a typo in the configuration is in the journal, not only nested in health.
        ``inputs``: the inputs' counters as the health report just composed has them (a
        second `Transport.stats` snapshot would walk every tracked processor again)."""
        warnings = self._fit_warnings.check(engine)
        if self._jitter_check is not None:
            warnings += self._jitter_check.check(assembler.tx_period_jitter_ppm)
        for warning in warnings:
            log.warning("%s", warning)
        sweeps = processor_sweeps(self.transports)
        for level, message in self._discards.check(
            assembler, engine, inputs, sweeps, self._clock()
        ):
            log.log(level, "%s", message)

    def health(
        self, assembler: AssemblerStats | None = None, engine: EngineStats | None = None
    ) -> HealthPayload:
        """The current health report (``assembler``, ``engine``: snapshots of their
        counters just taken)."""
        return compose_health(
            run_id=self.run_id,
            uptime_s=self._clock() - self._started,
            transports=self.transports,
            assembler=self.pipeline.assembler.stats if assembler is None else assembler,
            engine=self.engine_stats() if engine is None else engine,
            publisher=self.publisher.stats(),
            queue_drops=self.queue_drops,
            stage_errors=self.faults.by_stage,
            solver={
                "solver_workers": self.config.solver_processes,
                "solver_restarts": sum(solver.restarts for solver in self.solvers),
                "solver_backlog": self.backlog,
            },
        )

    async def _watchdog(self) -> None:
        """WATCHDOG=1 every half ``WATCHDOG_USEC`` while the pipeline makes progress.

        It is withheld once an input has ended (its transport delivers nothing more,
        which only a restart repairs; an input that is merely silent, its processor
        off, keeps it fed), while the outbox is stuck (connected, messages waiting,
        none delivered), or while a batch has been solving for longer than ``[solver]
        batch_timeout_s`` plus one interval: a worker process that long over a batch is
        replaced by the service itself (`ProcessSolver.solve`), so only a solver thread,
        or a replacement that failed to start (`_replace`), makes systemd restart the
        service.
        """
        interval = watchdog_interval_s()
        if interval is None:
            return
        hung_after_s = self.config.solver.batch_timeout_s + interval
        last_published = self.publisher.stats().published
        withheld_for: list[str] = []
        while True:
            await asyncio.sleep(interval)
            stats = self.publisher.stats()
            stuck_outbox = (
                stats.connected and stats.outbox_depth > 0 and (stats.published == last_published)
            )
            now = time.monotonic()
            stuck_solver = any(
                s.busy_since is not None and now - s.busy_since > hung_after_s
                for s in self.solvers
            )
            last_published = stats.published
            reasons = [
                *(["the outbox is stuck"] if stuck_outbox else []),
                *(["a solve hangs"] if stuck_solver else []),
                *(f"input {name} ended" for name in sorted(self.ended_inputs)),
                *(f"{name} not replaced" for name in sorted(self.unreplaced_solvers)),
            ]
            if reasons != withheld_for:  # logged when it changes, not every interval
                if reasons:
                    log.warning("watchdog withheld: %s", "; ".join(reasons))
                else:
                    log.warning("watchdog fed again")
                withheld_for = reasons
            if not reasons:
                self._notifier.watchdog()


def _gone(solver: Solver) -> TypeGuard[ProcessSolver]:
    """A worker process that died or hung, for `Service._replace` to replace."""
    return isinstance(solver, ProcessSolver) and solver.broken


async def _cancelled(tasks: list[asyncio.Task[None]]) -> None:
    """Cancel ``tasks`` and wait for them to end (idempotent)."""
    for task in tasks:
        task.cancel()
    await asyncio.gather(*tasks, return_exceptions=True)
