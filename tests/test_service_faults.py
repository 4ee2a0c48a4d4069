"""A failing stage never stops acquisition: counted always, logged once per kind.

Faults are injected into the live service's stages (one arrival in ten, one
deadline tick, one health report, one input's transport) while the emulator
plays the seed setup; the poses around them must still arrive and match the
emulator's truth, and each fault must be in the health report's counters and
in the log exactly once.
"""

from __future__ import annotations

import asyncio
import json
import logging
import os
import signal
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
import pytest

from drivers.base import Arrival
from drivers.virtual import VirtualTransport
from simulator.emulator import Emulator
from simulator.outputs import VirtualSink
from simulator.runner import send
from simulator.scenario import Scenario
from tests.broker import MosquittoBroker, Subscriber
from tests.notify_socket import systemd_listening, watchdog_pings_within
from tests.service_harness import (
    SCENARIOS,
    exited,
    play,
    pose_errors,
    poses_until,
    running,
    service_config,
)
from wmps_acq.assembler import CycleFrame
from wmps_acq.config import load_config
from wmps_acq.service import solving
from wmps_acq.service.faults import StageFaults
from wmps_acq.service.runner import Service
from wmps_acq.service.solving import ProcessSolver, SolvedBatch

PLAYED_S = 2.0
DEPLOY_CONFIG = Path(__file__).resolve().parent.parent / "deploy" / "liu2013.toml"
#: The configuration needs an input; the tests hand the service virtual transports instead.
UNUSED_INPUT = [{"kind": "udp", "bind": "127.0.0.1:0"}]
#: A pose is right within this many of its own stated 1-sigma (plus a small floor).
SIGMAS = 5.0

T = TypeVar("T")


class InjectedError(Exception):
    """The failure a test puts into a stage."""


def _stage(record: logging.LogRecord) -> str:
    """The stage a `StageFaults` log record names (its first argument)."""
    assert isinstance(record.args, tuple)
    return str(record.args[0])


def test_each_kind_is_logged_once_and_every_occurrence_counted(
    caplog: pytest.LogCaptureFixture,
) -> None:
    faults = StageFaults()
    with caplog.at_level(logging.ERROR, logger="wmps_acq.service"):
        for _ in range(5):
            faults.record("input udp", "an arrival could not be processed", InjectedError("a"))
        faults.record("input udp", "an arrival could not be processed", KeyError("b"))
        faults.record("deadline", "closing cycles failed", InjectedError("c"))
    assert faults.by_stage == {"input udp": 6, "deadline": 1}
    assert faults.total == 7
    logged = [(_stage(r), r.exc_info[1]) for r in caplog.records if r.exc_info]
    assert [(stage, type(exc)) for stage, exc in logged] == [
        ("input udp", InjectedError),
        ("input udp", KeyError),
        ("deadline", InjectedError),
    ]


def _failing(every: int, call: Callable[..., T], counter: list[int]) -> Callable[..., T]:
    """``call``, except that every ``every``-th call raises `InjectedError` (counted)."""
    calls = 0

    def wrapped(*args: Any) -> T:
        nonlocal calls
        calls += 1
        if calls % every == 0:
            counter.append(calls)
            raise InjectedError(f"call {calls}")
        return call(*args)

    return wrapped


def _failing_once(call: Callable[..., T], at: int, counter: list[int]) -> Callable[..., T]:
    """``call``, except that call number ``at`` raises `InjectedError`."""
    calls = 0

    def wrapped(*args: Any) -> T:
        nonlocal calls
        calls += 1
        if calls == at:
            counter.append(calls)
            raise InjectedError(f"call {calls}")
        return call(*args)

    return wrapped


async def _health_with_errors(sub: Subscriber, stages: set[str]) -> dict[str, Any]:
    """The first health report that counts a failure of every one of ``stages``."""
    while True:
        message = await sub.messages.get()
        if str(message.topic).endswith("/health"):
            assert isinstance(message.payload, bytes)
            health: dict[str, Any] = json.loads(message.payload)
            if stages <= set(health["engine"]["stage_errors_by_stage"]):
                return health


async def test_faults_in_arrivals_ticks_and_health_leave_the_poses_right(
    mosquitto: MosquittoBroker, caplog: pytest.LogCaptureFixture
) -> None:
    scenario = Scenario.load(SCENARIOS / "liu2013.toml")
    emulator = Emulator(scenario)
    transport = VirtualTransport("faults-stages")
    config = service_config(
        scenario, mosquitto, UNUSED_INPUT, workers=0,
        mqtt={"host": mosquitto.host, "port": mosquitto.port, "qos": 1,
              "health_interval_s": 0.3},
    )  # fmt: skip
    service = Service(config, transports=[transport])
    ingest_faults: list[int] = []
    tick_faults: list[int] = []
    health_faults: list[int] = []
    pipeline = service.pipeline
    pipeline.ingest = _failing(10, pipeline.ingest, ingest_faults)  # type: ignore[method-assign]
    pipeline.tick = _failing_once(pipeline.tick, 5, tick_faults)  # type: ignore[method-assign]
    service.health = _failing_once(service.health, 1, health_faults)  # type: ignore[method-assign]
    with caplog.at_level(logging.ERROR, logger="wmps_acq.service"):
        async with (
            Subscriber(
                mosquitto, ["wmps/objects/+/pose", "wmps/health"], client_id="faults-stages"
            ) as sub,
            running(service),
        ):
            await play(emulator, [VirtualSink("faults-stages")], seconds=PLAYED_S)
            poses = await poses_until(sub, emulator.truth.clock(1).seconds(PLAYED_S - 0.1))
            health = await _health_with_errors(sub, {"input virtual:faults-stages", "health"})
    assert len(ingest_faults) >= 5
    assert (tick_faults, health_faults) == ([5], [1])
    # the health report published after the faults counts each one
    by_stage = health["engine"]["stage_errors_by_stage"]
    assert by_stage["deadline"] == 1
    assert by_stage["health"] == 1
    assert 1 <= by_stage["input virtual:faults-stages"] <= len(ingest_faults)
    assert service.faults.by_stage == {
        "input virtual:faults-stages": len(ingest_faults),
        "deadline": 1,
        "health": 1,
    }
    # each kind once in the log, with its traceback
    logged = [r for r in caplog.records if r.exc_info and r.exc_info[0] is InjectedError]
    assert sorted(_stage(r) for r in logged) == [
        "deadline",
        "health",
        "input virtual:faults-stages",
    ]
    # the arrivals around the lost ones are posed, and right
    truth = emulator.truth
    cycles = (PLAYED_S - 0.1) * min(t.rev_per_s for t in scenario.transmitters)
    assert len(poses) >= 0.8 * cycles  # one in ten arrivals lost leaves most cycles sufficient
    assert [p["seq"] for p in poses] == list(range(poses[0]["seq"], poses[0]["seq"] + len(poses)))
    for pose in poses:
        R_true, T_true = truth.pose_at("target", truth.clock(1).true_time(pose["t"]))
        dpos, drot = pose_errors(pose, R_true, T_true)
        assert dpos <= SIGMAS * float(np.linalg.norm(pose["std_position_mm"])) + 1e-3
        assert drot <= SIGMAS * float(np.linalg.norm(pose["std_rotation_deg"])) + 1e-5


class BreakingTransport(VirtualTransport):
    """A virtual transport whose driver fails (raises) once ``broken`` is set."""

    def __init__(self, channel: str) -> None:
        super().__init__(channel)
        self.broken = asyncio.Event()

    async def _recv_internal(self) -> Arrival | None:
        receiving = asyncio.ensure_future(super()._recv_internal())
        breaking = asyncio.ensure_future(self.broken.wait())
        try:
            done, _ = await asyncio.wait(
                {receiving, breaking}, return_when=asyncio.FIRST_COMPLETED
            )
        finally:
            receiving.cancel()
            breaking.cancel()
        if receiving in done:
            return receiving.result()
        raise InjectedError("the driver broke")


async def test_an_input_that_fails_withholds_the_watchdog_and_the_others_go_on(
    mosquitto: MosquittoBroker, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A transport that raised receives nothing more, which only a restart repairs:
    the watchdog is withheld (systemd restarts the service), while the poses from the
    other input keep coming until then."""
    notify = systemd_listening(tmp_path, monkeypatch)
    scenario = Scenario.load(SCENARIOS / "liu2013.toml")
    emulator = Emulator(scenario)
    good, breaking = VirtualTransport("faults-good"), BreakingTransport("faults-broken")
    config = service_config(scenario, mosquitto, UNUSED_INPUT, workers=0)
    service = Service(config, transports=[good, breaking])
    try:
        async with (
            Subscriber(mosquitto, ["wmps/objects/+/pose"], client_id="faults-input") as sub,
            running(service),
        ):
            playing = asyncio.create_task(
                play(emulator, [VirtualSink("faults-good")], seconds=PLAYED_S)
            )
            try:
                assert await watchdog_pings_within(notify, 0.4) >= 2  # both inputs open: fed
                breaking.broken.set()
                await watchdog_pings_within(notify, 0.2)  # the failure is met
                assert service.ended_inputs == {breaking.name}
                assert await watchdog_pings_within(notify, 0.5) == 0  # withheld
                await playing
            finally:
                playing.cancel()
            poses = await poses_until(sub, emulator.truth.clock(1).seconds(PLAYED_S - 0.1))
    finally:
        notify.close()
    assert service.faults.by_stage == {f"input {breaking.name}": 1}
    assert len(poses) >= 20


@pytest.mark.parametrize("noticed", ["when its pipe closes", "by the next batch"])
async def test_a_worker_killed_while_idle_is_replaced_and_no_cycle_is_lost(
    mosquitto: MosquittoBroker, monkeypatch: pytest.MonkeyPatch, noticed: str
) -> None:
    """An idle worker's death went unnoticed until the next batch, which was counted lost
    (`queue_drops.solver`) without ever reaching a worker. It is replaced as soon as its
    pipe closes (`solver_restarts` says so before any more data comes), and a batch
    that finds it gone all the same is handed to the replacement."""
    scenario = Scenario.load(SCENARIOS / "liu2013.toml")
    emulator = Emulator(scenario)
    clock = emulator.truth.clock(1)
    config = service_config(scenario, mosquitto, UNUSED_INPUT, workers=1)
    service = Service(config, transports=[VirtualTransport("faults-idle-death")])
    solver = service.solvers[0]
    assert isinstance(solver, ProcessSolver)
    replaced = asyncio.Event()
    restart = solver.restart

    async def restart_noted() -> None:
        await restart()
        replaced.set()

    monkeypatch.setattr(solver, "restart", restart_noted)
    if noticed == "by the next batch":  # as if the closed pipe were seen too late
        monkeypatch.setattr(solver, "_on_gone", None, raising=False)
    # idle for sure: every cycle of the first stretch closed (at its deadline) and solved
    sent, idle = False, asyncio.Event()
    solve = solver.solve

    async def solve_noted(cycles: list[CycleFrame]) -> SolvedBatch:
        try:
            return await solve(cycles)
        finally:
            open_cycles = service.pipeline.assembler.open_cycles()
            if sent and not any(open_cycles.values()) and service.backlog == 0:
                idle.set()

    monkeypatch.setattr(solver, "solve", solve_noted)
    datagrams = list(emulator.datagrams(PLAYED_S))
    first = [d for d in datagrams if d.host_time_s < 0.8]
    second = [d for d in datagrams if d.host_time_s >= 1.2]
    sink = VirtualSink("faults-idle-death")
    async with (
        Subscriber(mosquitto, ["wmps/objects/+/pose"], client_id="faults-idle-death") as sub,
        running(service),
    ):
        await send(first, [sink])
        sent = True
        async with asyncio.timeout(20):
            await idle.wait()
        pid = solver.pid
        assert pid is not None
        os.kill(pid, signal.SIGKILL)
        async with asyncio.timeout(20):
            await exited(pid)
            if noticed == "when its pipe closes":  # before any more data comes
                await replaced.wait()
                assert service.health().engine["solver_restarts"] == 1
        await send(second, [sink])
        poses = await poses_until(sub, clock.seconds(PLAYED_S - 0.1))
        assert replaced.is_set()
    assert solver.restarts == 1
    assert service.queue_drops["solver"] == 0  # no cycle lost: none was in its hands
    assert service.health().queue_drops["solver"] == 0
    assert service.faults.by_stage == {"solver-0": 1}  # the death, counted once
    seqs = [p["seq"] for p in poses]
    assert seqs == list(range(len(seqs)))  # numbered on across the replacement
    assert max(p["t"] for p in poses) >= clock.seconds(PLAYED_S - 0.1)


async def test_a_batch_a_dying_worker_never_read_is_handed_back_not_lost() -> None:
    """The worker dies with the batch still queued to it, unread (Linux then resets the
    pipe): the batch fails as not handed over, which the service gives the replacement
    (`NotHandedOverError`), not as lost with the worker."""
    solver = ProcessSolver(load_config(DEPLOY_CONFIG), "run-under-test", "solver-under-test")
    await solver.start()
    try:
        pid = solver.pid
        assert pid is not None
        os.kill(pid, signal.SIGSTOP)  # it reads nothing more
        solving_task = asyncio.create_task(solver.solve([]))
        await asyncio.sleep(0)  # one step: the batch is written, its answer awaited
        os.kill(pid, signal.SIGKILL)
        async with asyncio.timeout(10):
            with pytest.raises(solving.NotHandedOverError):
                await solving_task
        assert solver.broken
        await solver.restart()
        assert (await solver.solve([])).messages == []
    finally:
        await solver.stop()
