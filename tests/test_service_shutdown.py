"""Stopping the service in every state within systemd's TimeoutStopSec=10.

deploy/wmps-acq.service gives the service 10 s from SIGTERM before SIGKILL; the
contract wants the offline status published, a clean disconnect and exit 0. The
MQTT publisher's stop takes 5 s at most (a frozen broker); the solvers must not
add to it: they stop all at once and alongside it, and a worker that could only
answer what can no longer be published is killed at once.
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import signal
from pathlib import Path
from typing import Any

import pytest

from drivers.virtual import VirtualTransport
from simulator.scenario import Scenario
from tests.broker import MosquittoBroker
from tests.service_harness import SCENARIOS, exited, running, service_config
from wmps_acq.config import ServiceConfig, load_config
from wmps_acq.service import solving
from wmps_acq.service.runner import Service
from wmps_acq.service.solving import ProcessSolver

#: A generous bound on a whole shutdown: systemd's TimeoutStopSec=10 less a margin.
STOP_BOUND_S = 9.0
DEPLOY_CONFIG = Path(__file__).resolve().parent.parent / "deploy" / "liu2013.toml"
UNUSED_INPUT = [{"kind": "udp", "bind": "127.0.0.1:0"}]


def _config(broker: MosquittoBroker, workers: int, **sections: Any) -> ServiceConfig:
    """The seed setup with ``workers`` solver processes (a point per worker beyond the
    first, so that each has something to own)."""
    scenario = Scenario.load(SCENARIOS / "liu2013.toml")
    points = [{"name": f"p{k}", "processor": 1, "channel": 10 + k} for k in range(workers - 1)]
    return service_config(
        scenario, broker, UNUSED_INPUT, workers=workers, points=points, **sections
    )


def _signal_all(pids: list[int], signum: signal.Signals) -> None:
    for pid in pids:
        with contextlib.suppress(ProcessLookupError):  # already gone (killed by the stop)
            os.kill(pid, signum)


async def test_a_stop_with_every_worker_hung_and_the_broker_frozen_ends_in_time(
    mosquitto: MosquittoBroker,
) -> None:
    """The worst state: two workers that read nothing (stopped) and a broker that takes
    nothing. One after another behind the publisher's stop, the workers' stops took 5 + 5
    + 5 s; together and alongside it, the publisher's 5 s."""
    config = _config(mosquitto, workers=2)
    service = Service(config, transports=[VirtualTransport("shutdown-hung")])
    stop = asyncio.Event()
    task = asyncio.create_task(service.run(stop))
    pids: list[int] = []
    try:
        async with asyncio.timeout(30):
            await service.ready.wait()
            await service.publisher.wait_connected()
        for solver in service.solvers:
            assert isinstance(solver, ProcessSolver)
            assert solver.pid is not None
            pids.append(solver.pid)
        _signal_all(pids, signal.SIGSTOP)
        mosquitto.pause()
        stop.set()
        async with asyncio.timeout(STOP_BOUND_S):
            await task
        async with asyncio.timeout(STOP_BOUND_S):  # killed, not left behind
            for pid in pids:
                await exited(pid)
    finally:
        mosquitto.resume()
        _signal_all(pids, signal.SIGCONT)
        if not task.done():
            task.cancel()
            await asyncio.gather(task, return_exceptions=True)
    assert all(s.pid is None for s in service.solvers if isinstance(s, ProcessSolver))


async def test_a_worker_stopped_with_a_batch_in_hand_is_killed_at_once(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """Its answer could no longer be published (the feeder gave up on it): no grace for
    it, however long the one an idle worker gets."""
    monkeypatch.setattr(solving, "STOP_TIMEOUT_S", 60.0)
    solver = ProcessSolver(load_config(DEPLOY_CONFIG), "run-under-test", "solver-under-test")
    await solver.start()
    pid = solver.pid
    assert pid is not None
    try:
        os.kill(pid, signal.SIGSTOP)  # it takes the batch, and never answers
        solving_task = asyncio.create_task(solver.solve([]))
        await asyncio.sleep(0)  # one step: the batch is written, its answer awaited
        solving_task.cancel()  # what the service's stop does to its feeders
        await asyncio.gather(solving_task, return_exceptions=True)
        async with asyncio.timeout(STOP_BOUND_S):
            await solver.stop()
            await exited(pid)
    finally:
        _signal_all([pid], signal.SIGCONT)
        await solver.stop()


async def test_stopping_idle_workers_stops_them_all(mosquitto: MosquittoBroker) -> None:
    """The usual case: the workers take the stop message and exit by themselves."""
    config = _config(mosquitto, workers=2)
    service = Service(config, transports=[VirtualTransport("shutdown-idle")])
    pids: list[int] = []
    async with running(service):
        pids = [s.pid for s in service.solvers if isinstance(s, ProcessSolver) and s.pid]
    assert len(pids) == 2
    async with asyncio.timeout(STOP_BOUND_S):
        for pid in pids:
            await exited(pid)
