"""Solving off the event loop: object assignment, merged counters, a worker that dies.

The acceptance side (poses against truth through worker processes and through
the in-process thread) is in test_service_e2e.py and test_service_cell.py.
"""

from __future__ import annotations

import asyncio
import copy
import logging
import os
import signal
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from simulator.emulator import Emulator
from simulator.outputs import UdpSink
from simulator.scenario import Scenario
from simulator.truth import Truth
from tests.broker import MosquittoBroker, Subscriber
from tests.notify_socket import notifications_until, systemd_listening, watchdog_pings_within
from tests.service_harness import (
    SCENARIOS,
    StalledSolver,
    exited,
    free_udp_port,
    offline_pipeline,
    play,
    pose_errors,
    poses_until,
    running,
    service_config,
)
from wmps_acq.assembler import CycleFrame
from wmps_acq.config import ServiceConfig, load_config
from wmps_acq.demo.run import demo_config
from wmps_acq.engine.pose_engine import EngineStats
from wmps_acq.errors import SolverError
from wmps_acq.service import runner
from wmps_acq.service.pipeline import Pipeline
from wmps_acq.service.runner import SOLVE_QUEUE_LIMIT, Service
from wmps_acq.service.solving import (
    SOLVE_BATCH_LIMIT,
    ProcessSolver,
    SolvedBatch,
    ThreadSolver,
    assign_objects,
    merge_stats,
    solve_batch,
)

DEPLOY_CONFIG = Path(__file__).resolve().parent.parent / "deploy" / "liu2013.toml"


def test_objects_are_dealt_round_robin_and_each_has_one_owner() -> None:
    names = ["a", "b", "c", "d", "e"]
    groups = assign_objects(names, 2)
    assert groups == [frozenset({"a", "c", "e"}), frozenset({"b", "d"})]
    assert assign_objects(names, 1) == [frozenset(names)]
    assert sorted(n for g in assign_objects(names, 3) for n in g) == names


def test_merged_counters_add_up_per_name() -> None:
    one = EngineStats(solved={"a": 3}, methods={"track": 2, "all_planes": 1},
                      unknown_transmitter_planes=1)  # fmt: skip
    two = EngineStats(solved={"b": 5}, methods={"track": 4}, invalid_angle_planes=2,
                      still_cycles={"b": 5}, last_insufficient={"b": "auto: old"})  # fmt: skip
    later = EngineStats(last_insufficient={"b": "auto: new"})  # b's solver, restarted
    merged = merge_stats([one, two, later])
    assert merged.last_insufficient == {"b": "auto: new"}
    assert merged.solved == {"a": 3, "b": 5}
    assert merged.methods == {"track": 6, "all_planes": 1}
    assert merged.still_cycles == {"b": 5}
    assert (merged.unknown_transmitter_planes, merged.invalid_angle_planes) == (1, 2)
    assert one.methods == {"track": 2, "all_planes": 1}  # the parts are left as they were


async def _first_poses(sub: Subscriber, n: int) -> list[dict[str, Any]]:
    poses: list[dict[str, Any]] = []
    while len(poses) < n:
        poses += await poses_until(sub, -np.inf)
    return poses


def _assert_the_new_worker_tracks_on(
    truth: Truth, before: list[dict[str, Any]], after: list[dict[str, Any]], since_s: float
) -> None:
    """The poses after ``since_s`` (true time), the replacement worker's: a new track,
    still right against the truth; and it numbers on: every seq of the run once, in
    order (QoS 0, one session)."""
    late = [p for p in after if truth.clock(1).true_time(p["t"]) > since_s]
    assert len(late) >= 10
    for pose in late:
        R_true, T_true = truth.pose_at("target", truth.clock(1).true_time(pose["t"]))
        dpos, _ = pose_errors(pose, R_true, T_true)
        assert dpos <= 5.0 * float(np.linalg.norm(pose["std_position_mm"])) + 1e-3
    seqs = [p["seq"] for p in before + after]
    assert seqs == sorted(set(seqs))


@pytest.mark.parametrize(
    "fault",
    [
        pytest.param(signal.SIGKILL, id="killed"),
        # stopped: a worker that no longer answers, as one caught in a solve that never ends
        pytest.param(signal.SIGSTOP, id="hung"),
    ],
)
async def test_a_dead_or_hung_solver_worker_is_replaced_and_poses_go_on(
    mosquitto: MosquittoBroker, fault: signal.Signals
) -> None:
    scenario = Scenario.load(SCENARIOS / "liu2013.toml")
    emulator = Emulator(scenario)
    truth = emulator.truth
    port = free_udp_port()
    config = service_config(scenario, mosquitto, [{"kind": "udp", "bind": f"127.0.0.1:{port}"}])
    # a hung worker is replaced after this (a batch of the seed setup takes ~1 ms)
    config = config.model_copy(
        update={"solver": config.solver.model_copy(update={"batch_timeout_s": 0.5})}
    )
    service = Service(config)
    solver = service.solvers[0]
    assert isinstance(solver, ProcessSolver)
    async with (
        Subscriber(mosquitto, ["wmps/objects/+/pose"], client_id="solver-kill") as sub,
        running(service),
    ):
        first_pid = solver.pid
        assert first_pid is not None
        assert first_pid != os.getpid()
        sink = await UdpSink("127.0.0.1", port).open([p.id for p in scenario.processors])
        playing = asyncio.create_task(play(emulator, [sink], seconds=2.5))
        try:
            before = await _first_poses(sub, 5)  # numbered 0-4 by the first worker
            os.kill(first_pid, fault)
            await playing
        finally:
            playing.cancel()
            sink.close()
        after = await poses_until(sub, truth.clock(1).seconds(2.4))
        health = service.health()
        assert solver.pid not in (None, first_pid)
    async with asyncio.timeout(10):
        await exited(first_pid)  # a hung worker is killed, not left behind
    assert solver.restarts == 1
    assert health.engine["solver_restarts"] == 1
    assert health.engine["solver_workers"] == 1
    assert service.faults.by_stage["solver-0"] >= 1  # the worker's end, logged
    # a hung worker's batch is lost and counted; a killed one was most likely idle: the
    # next batch goes to its replacement (a batch it had read when it died is counted)
    assert health.queue_drops["solver"] >= (1 if fault == signal.SIGSTOP else 0)
    # the counters are the run's: the first worker's poses still count after it died
    assert health.poses_per_object["target"] >= len(before) + len(after)
    _assert_the_new_worker_tracks_on(truth, before, after, since_s=1.5)


async def test_a_replacement_that_cannot_start_is_retried_and_withholds_the_watchdog(
    mosquitto: MosquittoBroker,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    caplog: pytest.LogCaptureFixture,
) -> None:
    """The worker killed while no new one can start (its interpreter gone: what a fork
    the kernel refuses looks like too): the service stays up, counts each failed start,
    logs the kind once, withholds the watchdog, and poses resume once a start works."""
    notify = systemd_listening(tmp_path, monkeypatch)
    monkeypatch.setattr(runner, "RESTART_BACKOFF_S", 0.1)
    scenario = Scenario.load(SCENARIOS / "liu2013.toml")
    emulator = Emulator(scenario)
    truth = emulator.truth
    port = free_udp_port()
    service = Service(
        service_config(scenario, mosquitto, [{"kind": "udp", "bind": f"127.0.0.1:{port}"}])
    )
    solver = service.solvers[0]
    assert isinstance(solver, ProcessSolver)
    failed_twice = asyncio.Event()
    record = service.faults.record

    def recording(stage: str, what: str, exc: Exception) -> None:
        record(stage, what, exc)
        if service.faults.by_stage["solver-0 restart"] >= 2:
            failed_twice.set()

    monkeypatch.setattr(service.faults, "record", recording)
    try:
        async with (
            Subscriber(mosquitto, ["wmps/objects/+/pose"], client_id="no-restart") as sub,
            running(service),
        ):
            sink = await UdpSink("127.0.0.1", port).open([p.id for p in scenario.processors])
            playing = asyncio.create_task(play(emulator, [sink], seconds=6.0))
            try:
                before = await _first_poses(sub, 3)
                assert await watchdog_pings_within(notify, 0.3) >= 2
                first_pid = solver.pid
                assert first_pid is not None
                with caplog.at_level(logging.WARNING, logger="wmps_acq.service"):
                    with monkeypatch.context() as patch:
                        patch.setattr(sys, "executable", str(tmp_path / "no-such-python"))
                        os.kill(first_pid, signal.SIGKILL)
                        async with asyncio.timeout(10):
                            await failed_twice.wait()
                        assert service.unreplaced_solvers == {solver.name}
                        await watchdog_pings_within(notify, 0.2)  # one interval to notice
                        assert await watchdog_pings_within(notify, 0.4) == 0
                    restart_logs = [r for r in caplog.records if "restart" in str(r.args)]
                    assert len(restart_logs) == 1  # logged once, however many failures
                    error = restart_logs[0].exc_info[1]  # type: ignore[index]
                    assert isinstance(error, SolverError)
                    assert isinstance(error.__cause__, FileNotFoundError)
                    async with asyncio.timeout(10):  # fed again once a worker runs
                        await notifications_until(notify, "WATCHDOG=1", [])
                    assert await watchdog_pings_within(notify, 0.5) >= 2
                    # the watchdog's state is logged as it changes, not every interval
                    messages = [r.getMessage() for r in caplog.records]
                    assert messages.count(f"watchdog withheld: {solver.name} not replaced") == 1
                    assert "watchdog fed again" in messages
                await playing
            finally:
                playing.cancel()
                sink.close()
            after = await poses_until(sub, truth.clock(1).seconds(5.9))
            health = service.health()
            replaced_pid = solver.pid
    finally:
        notify.close()
    assert replaced_pid not in (None, first_pid)
    assert solver.restarts == 1  # the failed starts are not restarts
    assert service.unreplaced_solvers == set()
    by_stage = health.engine["stage_errors_by_stage"]
    assert isinstance(by_stage, dict)
    assert by_stage["solver-0 restart"] == service.faults.by_stage["solver-0 restart"] >= 2
    _assert_the_new_worker_tracks_on(truth, before, after, since_s=4.5)  # died at ~0.2 s


@pytest.mark.parametrize("kind", ["process", "thread"])
async def test_a_cycle_that_raises_is_reported_and_the_solver_goes_on(kind: str) -> None:
    """Either solver answers a batch with a cycle it cannot solve with that cycle counted
    as failed, its traceback kept (the service's feeder counts and logs it): a bug in
    one cycle must not end acquisition."""
    config = load_config(DEPLOY_CONFIG)
    solver: ProcessSolver | ThreadSolver = (
        ProcessSolver(config, "run-under-test", "solver-under-test")
        if kind == "process"
        else ThreadSolver(Pipeline(config, "run-under-test", live_host_times=False))
    )
    await solver.start()
    try:
        failed = await solver.solve(["not a cycle"])  # type: ignore[list-item]
        assert (failed.failed, failed.messages) == (1, [])
        assert "AttributeError" in failed.failure
        if isinstance(solver, ProcessSolver):
            assert not solver.broken
        batch = await solver.solve([])
        assert batch.messages == []
        assert solver.restarts == 0
    finally:
        await solver.stop()
    if isinstance(solver, ProcessSolver):
        assert solver.pid is None


async def test_a_worker_that_dies_while_idle_fails_the_next_batch_instead_of_hanging() -> None:
    config = load_config(DEPLOY_CONFIG)
    solver = ProcessSolver(config, "run-under-test", "solver-under-test")
    await solver.start()
    try:
        pid = solver.pid
        assert pid is not None
        os.kill(pid, signal.SIGKILL)
        async with asyncio.timeout(10):
            await exited(pid)
            with pytest.raises(SolverError, match=r"gone|closed"):
                await solver.solve([])
        assert solver.broken
        await solver.restart()
        assert solver.restarts == 1
        assert (await solver.solve([])).messages == []
    finally:
        await solver.stop()


#: Runs the worker's entry point as `ProcessSolver` does, with an end of a closed socket
#: pair (the worker sees EOF and returns), failing with 3 if numpy is imported while
#: SIGINT or SIGTERM would still end the process.
_EARLY_SIGNALS = """
import builtins, runpy, signal, socket, sys
real_import = builtins.__import__
def checked_import(name, *args, **kwargs):
    if name.split(".")[0] in ("numpy", "scipy") and (
        signal.getsignal(signal.SIGINT) is not signal.SIG_IGN
        or signal.getsignal(signal.SIGTERM) is not signal.SIG_IGN
    ):
        sys.exit(3)
    return real_import(name, *args, **kwargs)
builtins.__import__ = checked_import
ours, theirs = socket.socketpair()
ours.close()
sys.argv = ["solver_worker", str(theirs.detach())]
runpy.run_module("wmps_acq.service.solver_worker", run_name="__main__")
"""


def test_a_worker_ignores_the_stop_signals_before_its_slow_imports() -> None:
    """A Ctrl-C (or systemctl stop) reaches the whole process group: arriving while the
    worker still imported numpy and scipy (1-2 s), it ended the worker with a traceback
    and the service's start with exit 1."""
    done = subprocess.run([sys.executable, "-c", _EARLY_SIGNALS], capture_output=True,
                          timeout=60, check=False)  # fmt: skip
    assert done.returncode == 0, done.stderr.decode()


@pytest.mark.skipif(not hasattr(os, "SCHED_BATCH"), reason="Linux scheduling policy")
async def test_a_worker_never_preempts_the_event_loop_on_wake_up() -> None:
    """The worker runs under SCHED_BATCH (`yield_to_event_loop`), the service under the
    default policy: the batch the loop writes must not take the loop's CPU from it."""
    config = load_config(DEPLOY_CONFIG)
    solver = ProcessSolver(config, "run-under-test", "solver-under-test")
    await solver.start()
    try:
        assert solver.pid is not None
        assert os.sched_getscheduler(solver.pid) == os.SCHED_BATCH
        assert os.sched_getscheduler(0) == os.SCHED_OTHER
    finally:
        await solver.stop()


def _liu2013(seconds: float) -> tuple[ServiceConfig, list[CycleFrame]]:
    """The seed setup's configuration (solving on a thread) and ``seconds`` of its cycles."""
    scenario = Scenario.load(SCENARIOS / "liu2013.toml")
    config = demo_config(scenario, ("127.0.0.1", 1883), 5005)
    config = config.model_copy(
        update={"solver": config.solver.model_copy(update={"workers": 0})}
    )
    _, cycles, _ = offline_pipeline(config, list(Emulator(scenario).datagrams(seconds)))
    return config, cycles


async def _fed(
    config: ServiceConfig, solver: StalledSolver, first: list[CycleFrame],
    then: list[CycleFrame],
) -> Service:
    """A service whose solver is handed ``first``, and ``then`` once that batch is being
    solved (queued behind it); returned once the solver has had the cycles it expects."""
    service = Service(config)
    service.solvers[0] = solver
    feeder = asyncio.create_task(service._feed(0))
    try:
        async with asyncio.timeout(10):
            service._enqueue(first)
            await solver.first_batch.wait()
            service._enqueue(then)
            solver.resume.set()
            await solver.all_batches.wait()
    finally:
        feeder.cancel()
    return service


async def _backlog(
    config: ServiceConfig, cycles: list[CycleFrame], delivered: int
) -> tuple[Service, StalledSolver]:
    """A service whose solver is stalled on ``cycles[0]`` while the rest queue up; returned
    once ``delivered`` cycles in all reached the solver."""
    stalled = StalledSolver(delivered)
    return await _fed(config, stalled, cycles[:1], cycles[1:]), stalled


async def test_a_backlog_reaches_the_solver_in_bounded_batches_in_order() -> None:
    """Cycles that queued while the solver was busy go on in batches of at most
    `SOLVE_BATCH_LIMIT` (each is pickled on the event loop), every one once, in order."""
    config, cycles = _liu2013(6.0)
    assert len(cycles) > 2 * SOLVE_BATCH_LIMIT + 1
    service, stalled = await _backlog(config, cycles, len(cycles))
    sizes = [len(b) for b in stalled.batches]
    assert sizes[0] == 1
    assert max(sizes[1:]) == SOLVE_BATCH_LIMIT
    assert sum(sizes) == len(cycles)
    assert [c for b in stalled.batches for c in b] == [(c.object, c.index) for c in cycles]
    assert service.queue_drops["solver"] == 0


async def test_a_backlog_beyond_the_queue_limit_drops_the_oldest_and_counts_them() -> None:
    """Memory stays bounded whatever the solver's delay: past `SOLVE_QUEUE_LIMIT` queued
    cycles the oldest go first, each counted; the newest are solved, in order."""
    config, once = _liu2013(2.0)
    cycles = once * (SOLVE_QUEUE_LIMIT // len(once) + 2)  # the same frames queued again
    backlog = cycles[1:]
    dropped = len(backlog) - SOLVE_QUEUE_LIMIT
    assert dropped > 0
    service, stalled = await _backlog(config, cycles, 1 + SOLVE_QUEUE_LIMIT)
    solved = [c for b in stalled.batches[1:] for c in b]
    assert solved == [(c.object, c.index) for c in backlog[dropped:]]
    assert service.queue_drops["solver"] == dropped


def test_a_cycle_whose_solve_raises_is_counted_and_the_rest_of_its_batch_goes_out(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """A bug in one cycle's solve lost the whole batch, with the poses of the cycles
    solved before it (counted as poses in health, never published)."""
    config, cycles = _liu2013(1.0)
    pipeline = Pipeline(config, "run-under-test", live_host_times=False)
    expected = len(
        solve_batch(Pipeline(config, "run-under-test", live_host_times=False), cycles[:6]).messages
    )
    solve_object = pipeline.engine.solve_object
    calls = 0

    def third_raises(*args: Any) -> Any:
        nonlocal calls
        calls += 1
        if calls == 3:
            raise ZeroDivisionError("a bug")
        return solve_object(*args)

    monkeypatch.setattr(pipeline.engine, "solve_object", third_raises)
    solved = solve_batch(pipeline, cycles[:6])
    assert (solved.failed, "ZeroDivisionError: a bug" in solved.failure) == (1, True)
    assert len(solved.messages) == expected - 1


class _FailingSolver(StalledSolver):
    """A solver whose first batch fails: as a whole (``SolverError``, the solver still
    usable) or in ``failed`` of its cycles; the batches after it succeed."""

    def __init__(self, failed: int | None) -> None:
        super().__init__(expected=5)  # the second batch: 4 + 1 cycles
        self.resume.set()
        self._failed = failed

    async def solve(self, cycles: list[CycleFrame]) -> SolvedBatch:
        await super().solve(cycles)
        if len(self.batches) > 1:
            return SolvedBatch([], EngineStats(), 0.0)
        if self._failed is None:
            raise SolverError("solving failed: a bug")
        return SolvedBatch([], EngineStats(), 0.0, self._failed, "Traceback: a bug")


@pytest.mark.parametrize("failed", [None, 2])
async def test_cycles_a_solver_could_not_solve_are_counted_as_dropped(
    failed: int | None,
) -> None:
    """A batch that fails as a whole (the solver not broken) vanished from health: cycles
    closed, no pose, no insufficient cycle, no drop; so did a batch's failed cycles."""
    config, cycles = _liu2013(1.0)
    # returned with the second batch handed over: the first's outcome is accounted
    service = await _fed(config, _FailingSolver(failed), cycles[:4], cycles[4:5])
    assert service.queue_drops["solver"] == (4 if failed is None else failed)
    assert service.faults.by_stage["solver-0" if failed is None else "solver-0 cycle"] == 1


async def test_a_stopped_worker_never_blocks_the_event_loop() -> None:
    """A batch far larger than the pipe's buffers, to a worker that does not read it (a
    stopped process): the loop goes on running, the batch fails after `batch_timeout_s`,
    and the worker is replaced."""
    config, once = _liu2013(2.0)
    config = config.model_copy(
        update={"solver": config.solver.model_copy(update={"batch_timeout_s": 0.5})}
    )
    # ~1 MB pickled (copies: pickle writes a repeated object once), where the socket
    # pair buffers a few hundred kB
    batch = [copy.deepcopy(c) for c in once * 20]
    solver = ProcessSolver(config, "run-under-test", "solver-under-test")
    await solver.start()
    late: list[float] = []

    async def ticking() -> None:
        while True:
            t0 = asyncio.get_running_loop().time()
            await asyncio.sleep(0.01)
            late.append(asyncio.get_running_loop().time() - t0 - 0.01)

    ticker = asyncio.create_task(ticking())
    try:
        first_pid = solver.pid
        assert first_pid is not None
        os.kill(first_pid, signal.SIGSTOP)
        async with asyncio.timeout(10):
            with pytest.raises(SolverError, match="hung"):
                await solver.solve(batch)
        assert solver.broken
        assert len(late) >= 20  # the loop ran all along
        assert max(late) < 0.25
        await solver.restart()
        await exited(first_pid)
        assert (await solver.solve(once[:3])).stats.solved
    finally:
        ticker.cancel()
        await solver.stop()
