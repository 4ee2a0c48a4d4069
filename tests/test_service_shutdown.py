"""Stopping the service in every state within systemd's TimeoutStopSec=10.

deploy/wmps-acq.service gives the service 10 s from SIGTERM before SIGKILL; the
contract wants the offline status published, a clean disconnect and exit 0. The
MQTT publisher's stop takes 5 s at most (a frozen broker); the solvers must not
add to it: they stop all at once and alongside it, and a worker that could only
answer what can no longer be published is killed at once.
"""

from __future__ import annotations

import ast
import asyncio
import contextlib
import json
import logging
import os
import signal
import subprocess
import sys
import threading
from pathlib import Path
from types import SimpleNamespace
from typing import Any, cast

import pytest

from drivers.virtual import VirtualTransport
from simulator.emulator import Emulator
from simulator.outputs import VirtualSink
from simulator.runner import send
from simulator.scenario import Scenario
from tests.broker import MosquittoBroker
from tests.notify_socket import notify_socket, pending, systemd_listening
from tests.service_harness import (
    SCENARIOS,
    exited,
    free_udp_port,
    running,
    service_config,
    solver_workers,
)
from wmps_acq.assembler import CycleFrame
from wmps_acq.config import ServiceConfig, load_config
from wmps_acq.engine.pose_engine import EngineStats
from wmps_acq.service import solving
from wmps_acq.service.pipeline import Pipeline
from wmps_acq.service.runner import Service
from wmps_acq.service.solving import SOLVE_BATCH_LIMIT, ProcessSolver, ThreadSolver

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


async def test_a_stop_while_the_workers_start_ends_the_start_at_once_without_ready(
    mosquitto: MosquittoBroker, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The stop comes while the first worker imports (its configuration just sent): the
    starts, all under way together, end there (one after another, 12 workers took 16 s,
    deaf to the stop, and READY=1 followed it); the workers still starting are killed."""
    notify = systemd_listening(tmp_path, monkeypatch)
    service = Service(_config(mosquitto, workers=3), transports=[VirtualTransport("start-up")])
    stop = asyncio.Event()
    first = service.solvers[0]
    assert isinstance(first, ProcessSolver)
    request = first._request

    async def stopping_request(message: object) -> object:
        stop.set()  # what SIGTERM does (commands/run.py)
        return await request(message)

    monkeypatch.setattr(first, "_request", stopping_request)
    try:
        async with asyncio.timeout(STOP_BOUND_S):
            await service.run(stop)
        seen = pending(notify)
    finally:
        notify.close()
    assert stop.is_set()
    assert not service.ready.is_set()
    assert "READY=1" not in seen
    assert "STOPPING=1" in seen
    assert not service.publisher.running  # never connected: no online status to undo
    assert solver_workers(os.getpid()) == []  # none left behind
    assert all(s.pid is None for s in service.solvers if isinstance(s, ProcessSolver))


#: `wmps-acq run` with SIGINT or SIGTERM sent to itself at a chosen point of its start-up:
#: "commands" while the CLI loads the command modules, "config" while the configuration
#: loads, "imports" while the service's modules import.
_SELF_STOPPED = """
import builtins, os, signal, sys
import wmps_acq.cli, wmps_acq.config
when, signum = sys.argv[1], getattr(signal, sys.argv[2])
if when == "commands":
    real_build = wmps_acq.cli.build_parser
    def build_parser():
        os.kill(os.getpid(), signum)
        return real_build()
    wmps_acq.cli.build_parser = build_parser
elif when == "config":
    real_load = wmps_acq.config.load_config
    def load_config(*args, **kwargs):
        os.kill(os.getpid(), signum)
        return real_load(*args, **kwargs)
    wmps_acq.config.load_config = load_config
else:
    real_import = builtins.__import__
    def checked_import(name, *args, **kwargs):
        if name == "wmps_acq.service.runner":
            builtins.__import__ = real_import
            os.kill(os.getpid(), signum)
        return real_import(name, *args, **kwargs)
    builtins.__import__ = checked_import
from wmps_acq.cli import main
sys.exit(main(["run", "--config", sys.argv[3]]))
"""


@pytest.mark.parametrize("signum", ["SIGTERM", "SIGINT"])
@pytest.mark.parametrize("when", ["commands", "config", "imports"])
async def test_a_stop_before_the_service_started_exits_0(
    tmp_path: Path, when: str, signum: str
) -> None:
    """From the CLI's first line on, a stop is a clean exit (0, no traceback, no
    READY=1): the handler was installed after the configuration and the imports, so
    SIGTERM in that second or so ended the process with -15; then at `run`'s first line,
    after the CLI had loaded every command module (~0.35 s: SIGTERM -15, SIGINT 1)."""
    notify = notify_socket(tmp_path)
    env = os.environ | {
        "WMPS_MQTT__PORT": str(free_udp_port()),  # never reached: nothing connects
        "WMPS_INPUTS": json.dumps([{"kind": "udp", "bind": "127.0.0.1:0"}]),
        "NOTIFY_SOCKET": str(tmp_path / "notify.sock"),
    }
    try:
        proc = await asyncio.create_subprocess_exec(
            sys.executable, "-c", _SELF_STOPPED, when, signum, str(DEPLOY_CONFIG),
            env=env, stderr=asyncio.subprocess.PIPE,
        )  # fmt: skip
        async with asyncio.timeout(30):
            _, err = await proc.communicate()
        seen = pending(notify)
    finally:
        notify.close()
    assert proc.returncode == 0, err.decode()
    assert b"Traceback" not in err
    assert "READY=1" not in seen


def _loaded_after(statement: str, prefixes: tuple[str, ...]) -> list[str]:
    """The modules starting with one of ``prefixes`` that a fresh interpreter holds after
    running ``statement``."""
    probe = (
        f"import sys; {statement}; "
        f"print(sorted(m for m in sys.modules if m.startswith({prefixes!r})))"
    )
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, check=True)
    loaded: list[str] = ast.literal_eval(out.stdout.decode().strip())
    return loaded


def test_the_commands_load_before_any_configuration_code() -> None:
    """The CLI loads every command module before any command starts, so one module's heavy
    import delays every command: check-config's imported the configuration package at its
    top (~0.3 s), calibrate's numpy (~0.25 s). The rule of commands/__init__.py: heavy
    imports inside ``run``."""
    statement = "from wmps_acq.cli import build_parser; build_parser()"
    assert _loaded_after(statement, ("wmps_acq.config", "numpy", "scipy", "pydantic")) == []


def test_neither_the_service_nor_a_solver_worker_imports_scipy_stats() -> None:
    """What the service and each solver worker import, they import before they listen:
    scipy.stats (for one chi2 quantile, which scipy.special gives) was ~0.4 s of both
    starts, ~0.8 s of a `run` with one worker in which its inputs were not yet open."""
    statement = (
        "import wmps_acq.commands.run, wmps_acq.service.solving, wmps_acq.service.pipeline"
    )
    assert "scipy.special" in _loaded_after(statement, ("scipy.special",))  # the probe works
    assert _loaded_after(statement, ("scipy.stats",)) == []


async def test_a_stop_never_waits_on_the_solver_thread_with_the_loop_blocked(
    mosquitto: MosquittoBroker, caplog: pytest.LogCaptureFixture
) -> None:
    """``workers = 0``: a batch that does not end (here: until the test lets it) held the
    event loop in the thread pool's shutdown for as long (20 s measured), MQTT's offline
    status with it. The stop returns while the solve still runs; the thread is left to
    end by itself."""
    scenario = Scenario.load(SCENARIOS / "liu2013.toml")
    emulator = Emulator(scenario)
    config = service_config(scenario, mosquitto, UNUSED_INPUT, workers=0)
    service = Service(config, transports=[VirtualTransport("thread-stop")])
    busy, release = threading.Event(), threading.Event()
    real_solve = service.pipeline.solve

    def endless_solve(cycles: Any) -> Any:
        busy.set()
        release.wait()
        return real_solve(cycles)

    service.pipeline.solve = endless_solve  # type: ignore[method-assign]
    # only so that the old behaviour fails this test instead of hanging it: a loop held
    # by a blocked stop cannot even time out
    valve = threading.Timer(3 * STOP_BOUND_S, release.set)
    stop = asyncio.Event()
    task = asyncio.create_task(service.run(stop))
    datagrams = list(emulator.datagrams(1.5))
    ticks = 0

    async def ticking() -> None:
        nonlocal ticks
        while True:
            await asyncio.sleep(0.01)
            ticks += 1

    ticker = asyncio.create_task(ticking())
    try:
        async with asyncio.timeout(30):
            await service.ready.wait()
            await service.publisher.wait_connected()
        playing = asyncio.create_task(send(datagrams, [VirtualSink("thread-stop")]))
        assert await asyncio.to_thread(busy.wait, 30)
        playing.cancel()
        valve.start()
        ticks = 0
        stop.set()
        with caplog.at_level(logging.WARNING, logger="wmps_acq.service.solving"):
            async with asyncio.timeout(STOP_BOUND_S):
                await task
        assert not release.is_set()  # returned while the solve still ran
        assert ticks > 0  # and the loop ran all along
        left = [r for r in caplog.records if "left to end by itself" in r.getMessage()]
        assert len(left) == 1  # waited for once (the service stops its solvers twice)
    finally:
        release.set()
        valve.cancel()
        ticker.cancel()
        if not task.done():
            task.cancel()
        await asyncio.gather(task, ticker, return_exceptions=True)


class _CountingPipeline:
    """A stand-in for `Pipeline` that counts the cycles it solves (into nothing), and
    stops at cycle ``hold_at`` until ``release`` is set."""

    def __init__(self, hold_at: int = 0) -> None:
        self.solved = 0
        self.hold_at = hold_at
        self.held, self.release = threading.Event(), threading.Event()
        self.engine = SimpleNamespace(stats=EngineStats())

    def solve(self, cycles: Any) -> Any:
        self.solved += 1
        if self.solved == self.hold_at:
            self.held.set()
            self.release.wait(30)
        return SimpleNamespace(poses=[], points=[])


def _cycles(n: int) -> list[CycleFrame]:
    return cast(list[CycleFrame], [SimpleNamespace(index=k) for k in range(n)])


async def test_the_solver_thread_takes_a_long_batch_in_parts_a_stop_waits_for_one() -> None:
    """A replay hands the thread whatever has queued (714 cycles, 0.46 s measured), and a
    stop cannot interrupt a thread: it waited for all of it. Now for the part in progress
    (`SOLVE_BATCH_LIMIT` cycles) at most; a batch not stopped is solved whole."""
    whole = _CountingPipeline()
    solver = ThreadSolver(cast(Pipeline, whole))
    try:
        batch = await solver.solve(_cycles(3 * SOLVE_BATCH_LIMIT + 5))
        assert (whole.solved, batch.failed, batch.messages) == (3 * SOLVE_BATCH_LIMIT + 5, 0, [])
    finally:
        await solver.stop()

    held = _CountingPipeline(hold_at=10)
    solver = ThreadSolver(cast(Pipeline, held))
    solving_task = asyncio.create_task(solver.solve(_cycles(3 * SOLVE_BATCH_LIMIT + 5)))
    try:
        assert await asyncio.to_thread(held.held.wait, 30)
        solving_task.cancel()  # what a stop does to the replay's solver task
        await asyncio.gather(solving_task, return_exceptions=True)
    finally:
        held.release.set()
        await solver.stop()
    assert held.solved == SOLVE_BATCH_LIMIT  # the part in progress, and no more
