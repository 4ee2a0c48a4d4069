"""Running the real service against the emulator and a real mosquitto, for tests.

The configuration is derived from the scenario the emulator plays (the
calibration the service would be given), so a test only chooses the inputs and
the solver method.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import socket
import time
import tomllib
from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Protocol

import numpy as np
from scipy.spatial.transform import Rotation

from drivers.base import Arrival
from simulator.emulator import Datagram, Emulator
from simulator.outputs import Sink
from simulator.runner import send as send_datagrams
from simulator.scenario import Scenario
from simulator.service_config import service_config_toml
from tests.broker import Subscriber
from wmps_acq.assembler import CycleFrame
from wmps_acq.config import ServiceConfig
from wmps_acq.demo.broker import free_udp_port
from wmps_acq.engine.pose_engine import EngineStats
from wmps_acq.payloads import PosePayload
from wmps_acq.protocol import Sweep, SweepFlags, encode_message
from wmps_acq.protocol.datagram import decode_datagrams
from wmps_acq.protocol.decode import decode_frame
from wmps_acq.protocol.stats import FrameAccounting, InputStats
from wmps_acq.service.pipeline import Pipeline
from wmps_acq.service.runner import Service
from wmps_acq.service.solving import SolvedBatch

__all__ = [
    "SCENARIOS",
    "HideRule",
    "StalledSolver",
    "VisibilityMask",
    "exited",
    "free_udp_port",
    "offline_pipeline",
    "offline_poses",
    "play",
    "pose_errors",
    "poses_until",
    "running",
    "service_config",
]

SCENARIOS = Path(__file__).resolve().parent.parent / "simulator" / "scenarios"


async def play(emulator: Emulator, sinks: list[Sink], seconds: float) -> int:
    """Send ``seconds`` of the emulator's run to ``sinks`` in real time.

    The run is computed first: computed while playing, in the test's own event
    loop, each chunk would hold back the sends after it (and the service with
    them) by tens of milliseconds, which a real processor never does.
    """
    return await send_datagrams(list(emulator.datagrams(seconds)), sinks)


class BrokerAddress(Protocol):
    """Where a configuration points MQTT (a `MosquittoBroker`, or `NOWHERE`)."""

    @property
    def host(self) -> str: ...

    @property
    def port(self) -> int: ...


@dataclass(frozen=True)
class _Address:
    host: str
    port: int


#: A broker address nothing listens on: for configurations that publish nothing
#: (`offline_pipeline`, health composed in the test).
NOWHERE = _Address("127.0.0.1", 1)


def offline_config(scenario: Scenario) -> ServiceConfig:
    """`service_config` of ``scenario`` for `offline_pipeline`: one UDP input, MQTT
    `NOWHERE`."""
    return service_config(scenario, NOWHERE, [{"kind": "udp", "bind": "127.0.0.1:0"}])


def service_config(
    scenario: Scenario,
    broker: BrokerAddress,
    inputs: list[dict[str, Any]],
    *,
    method: str = "auto",
    workers: int | None = None,
    **sections: Any,
) -> ServiceConfig:
    """The service configuration that matches ``scenario`` (true calibration).

    ``workers``: solver processes (None: the default; 0: the in-process thread).
    ``sections`` replace whole top-level tables (e.g. ``mqtt={...}``).
    """
    mqtt = {
        "host": broker.host,
        "port": broker.port,
        "qos": 1,
        "reconnect_min_s": 0.05,
        "reconnect_max_s": 0.5,
    }
    data = tomllib.loads(service_config_toml(scenario, inputs, mqtt))
    data["solver"]["method"] = method
    if workers is not None:
        data["solver"]["workers"] = workers
    # Generous: the test shares two cores with the emulator, the broker and the
    # subscriber; a cycle closed at a tight deadline under that load would be
    # incomplete (correctly so) and fail the exact plane counts asserted.
    data["assembler"] = {"deadline_ms": 200.0}
    data.update(sections)
    return ServiceConfig.model_validate(data)


@contextlib.asynccontextmanager
async def running(service: Service) -> AsyncIterator[Service]:
    """The service running in this loop until the block ends (then stopped cleanly)."""
    stop = asyncio.Event()
    task = asyncio.create_task(service.run(stop), name="service-under-test")
    try:
        async with asyncio.timeout(10):
            ready = asyncio.create_task(service.ready.wait())
            done, _ = await asyncio.wait({ready, task}, return_when=asyncio.FIRST_COMPLETED)
            if task in done:
                ready.cancel()
                task.result()  # raises what stopped the service
            await service.publisher.wait_connected()
        yield service
    finally:
        stop.set()
        async with asyncio.timeout(15):
            await task


async def exited(pid: int) -> None:
    """Return once process ``pid`` (not necessarily our child) has exited: its pidfd
    turns readable then."""
    try:
        fd = os.pidfd_open(pid)
    except ProcessLookupError:
        return
    loop = asyncio.get_running_loop()
    done = loop.create_future()
    loop.add_reader(fd, done.set_result, None)
    try:
        await done
    finally:
        loop.remove_reader(fd)
        os.close(fd)


async def poses_until(
    subscriber: Subscriber, t_end_s: float, *, timeout_s: float = 20.0
) -> list[dict[str, Any]]:
    """Pose payloads received until one describes an instant at or after ``t_end_s``."""
    poses: list[dict[str, Any]] = []
    async with asyncio.timeout(timeout_s):
        while not poses or poses[-1]["t"] < t_end_s:
            message = await subscriber.messages.get()
            if "/pose" in str(message.topic):
                assert isinstance(message.payload, bytes)
                poses.append(json.loads(message.payload))
    return poses


def pose_errors(
    pose: dict[str, Any], R_true: np.ndarray, T_true: np.ndarray
) -> tuple[float, float]:
    """(position error mm, rotation error deg) of a pose payload against the truth."""
    R = np.array(pose["rotation"])
    dpos = float(np.linalg.norm(np.array(pose["position_mm"]) - T_true))
    drot = float(np.degrees(Rotation.from_matrix(R @ R_true.T).magnitude()))
    return dpos, drot


#: Decides whether plane ``plane`` (1 or 2) of transmitter ``tx`` is hidden from
#: receiver channel ``channel`` at host time ``t``.
HideRule = Callable[[float, int, int, int], bool]


class VisibilityMask:
    """A sink wrapper that hides chosen fans from chosen receivers (a programmable obstacle).

    Each SWEEP's valid bits are cleared (and its delay zeroed) for the hidden
    planes, and the frame re-encoded with its own sequence number, exactly as a
    processor reports a fan it did not see.
    """

    def __init__(self, sink: Sink, hide: HideRule) -> None:
        self.sink = sink
        self.hide = hide

    def send(self, datagram: Datagram) -> None:
        frames = [self._masked(datagram.host_time_s, f) for f in datagram.frames]
        self.sink.send(Datagram(datagram.host_time_s, datagram.processor_id, frames))

    def _masked(self, t: float, frame: bytes) -> bytes:
        message = decode_frame(frame)
        if not isinstance(message, Sweep):
            return frame
        flags, dt1, dt2 = message.flags, message.dt1, message.dt2
        if self.hide(t, message.channel, message.transmitter_id, 1):
            flags, dt1 = flags & ~SweepFlags.DT1_VALID, 0
        if self.hide(t, message.channel, message.transmitter_id, 2):
            flags, dt2 = flags & ~SweepFlags.DT2_VALID, 0
        seq = int.from_bytes(frame[6:8], "little")
        return encode_message(replace(message, flags=int(flags), dt1=dt1, dt2=dt2), seq)

    def close(self) -> None:
        self.sink.close()


def offline_pipeline(
    config: ServiceConfig, datagrams: list[Datagram]
) -> tuple[Pipeline, list[CycleFrame], InputStats]:
    """The service's datagram decoding and pipeline fed ``datagrams`` in one process and
    without timing (deterministic: the same input closes the same cycles): the pipeline,
    every cycle it closed (flushed at the end) and the input counters."""
    pipeline = Pipeline(config, "run-under-test", live_host_times=False)  # emulated times
    accounting, stats = FrameAccounting(), InputStats()
    cycles = []
    for d in datagrams:
        peer = f"127.0.0.1:{5000 + d.processor_id}"
        [(frames, messages)] = decode_datagrams([b"".join(d.frames)], peer, accounting, stats)
        cycles += pipeline.ingest(Arrival(d.host_time_s, "udp", frames, messages, peer))
    cycles += pipeline.flush()
    return pipeline, cycles, stats


def offline_poses(
    config: ServiceConfig, datagrams: list[Datagram]
) -> tuple[list[PosePayload], InputStats]:
    """Every pose `offline_pipeline` makes of ``datagrams``, and the input counters."""
    pipeline, cycles, stats = offline_pipeline(config, datagrams)
    return pipeline.solve(cycles).poses, stats


class StalledSolver:
    """A stand-in `Solver` whose batches wait until ``resume`` is set (a worker busy, hung
    or restarting, while cycles queue up); it records the cycles of every batch it is
    handed and, as a real solver does, since when its batch is in progress."""

    restarts = 0

    def __init__(self, expected: int = 1) -> None:
        """``expected``: the cycles in all after which `all_batches` is set."""
        self.resume = asyncio.Event()
        self.batches: list[list[tuple[str, int]]] = []
        self.first_batch = asyncio.Event()
        self.all_batches = asyncio.Event()
        self.busy_since: float | None = None
        self._expected = expected

    async def start(self) -> None:
        return None

    async def solve(self, cycles: list[CycleFrame]) -> SolvedBatch:
        self.busy_since = time.monotonic()
        try:
            self.batches.append([(c.object, c.index) for c in cycles])
            self.first_batch.set()
            if sum(len(b) for b in self.batches) >= self._expected:
                self.all_batches.set()
            await self.resume.wait()
        finally:
            self.busy_since = None
        return SolvedBatch([], EngineStats(), 0.0)

    def stats(self) -> EngineStats:
        return EngineStats()

    async def stop(self) -> None:
        return None


def solver_workers(parent: int) -> list[int]:
    """Pids of the solver worker processes whose parent is ``parent`` (Linux /proc)."""
    out = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
            cmdline = (entry / "cmdline").read_bytes()
        except OSError:  # gone meanwhile
            continue
        if int(stat.rsplit(")", 1)[1].split()[1]) == parent and b"solver_worker" in cmdline:
            out.append(int(entry.name))
    return out


async def wait_udp_bound(port: int) -> None:
    """Until a process (the service in a subprocess) has bound UDP ``port`` on 127.0.0.1,
    found by polling a bind of it."""
    while True:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
            try:
                probe.bind(("127.0.0.1", port))
            except OSError:
                return
        await asyncio.sleep(0.05)  # poll interval while the subprocess starts
