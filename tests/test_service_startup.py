"""What arrives while the solver workers start is acquired and posed, not lost.

A worker takes seconds to start (a fresh interpreter importing numpy and scipy). The
inputs were opened only once every worker had answered, so for those seconds nothing
read them: a UDP socket not yet bound drops what is sent to it, and a restart of the
service (systemd's, after a fault) lost that much of the stream on top of its own stop.
"""

from __future__ import annotations

import asyncio
import json
from typing import Any

import numpy as np
import pytest

from drivers.virtual import VirtualTransport
from simulator.emulator import Emulator
from simulator.outputs import VirtualSink
from tests.broker import MosquittoBroker, Subscriber
from tests.service_harness import offline_poses, play, pose_errors, service_config
from tests.tracking_scenes import moves, scenario
from wmps_acq.service.runner import Service
from wmps_acq.service.solving import ProcessSolver

SCENE = scenario(moves(0.0), 2.0)  # a still target in the seed setup
#: Seconds of the stream sent while the worker's start is held.
HELD_S = 1.0


async def test_what_arrives_while_the_workers_start_is_posed(
    mosquitto: MosquittoBroker, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The worker's start held while a second of the stream is sent: every datagram is
    delivered to the open input, and once the worker runs, every cycle of that second is
    published, each pose where the offline pipeline puts it (the same data, no timing)."""
    emulator = Emulator(SCENE, seed=3)
    datagrams = list(emulator.datagrams(HELD_S))
    config = service_config(SCENE, mosquitto, [{"kind": "udp", "bind": "127.0.0.1:0"}], workers=1)
    expected = offline_poses(config, datagrams)[0]
    assert len(expected) >= 20  # the seed setup's ~30 poses a second, less the warm-up
    service = Service(config, transports=[VirtualTransport("startup")])
    [solver] = service.solvers
    assert isinstance(solver, ProcessSolver)
    starting, release = asyncio.Event(), asyncio.Event()
    start = solver.start

    async def held_start() -> None:
        starting.set()
        await release.wait()
        await start()

    monkeypatch.setattr(solver, "start", held_start)
    stop = asyncio.Event()
    async with Subscriber(mosquitto, ["wmps/objects/+/pose"], client_id="startup") as sub:
        task = asyncio.create_task(service.run(stop), name="service-under-test")
        try:
            async with asyncio.timeout(10):
                await starting.wait()
            sink = VirtualSink("startup")
            await play(Emulator(SCENE, seed=3), [sink], seconds=HELD_S)
            assert (sink.datagrams, sink.undelivered) == (len(datagrams), 0)
            assert not service.ready.is_set()
            release.set()
            poses: list[dict[str, Any]] = []
            async with asyncio.timeout(30):
                while len(poses) < len(expected):
                    message = await sub.messages.get()
                    assert isinstance(message.payload, bytes)
                    poses.append(json.loads(message.payload))
        finally:
            stop.set()
            async with asyncio.timeout(15):
                await task
    assert [p["seq"] for p in poses] == list(range(len(expected)))
    truth = emulator.truth
    for pose, reference in zip(poses, expected, strict=True):
        assert pose["t"] == pytest.approx(reference.t, abs=1e-3)  # the same cycle
        R_true, T_true = truth.pose_at("target", truth.clock(1).true_time(pose["t"]))
        position_error, _ = pose_errors(pose, R_true, T_true)
        assert position_error < 5.0 * float(np.linalg.norm(pose["std_position_mm"]))
