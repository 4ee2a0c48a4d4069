"""The floor under issue 5's CPU goals: what the libraries the service is built on cost
by themselves at its loads, with none of the service's own work between them.

`bench/load.py` says what the service costs; this says how much of that no service
built on asyncio, aiomqtt, pydantic and scipy can avoid, measured on the same host in
the same run, so that the gap between the two is the service's own. Four parts:

* **loop**: one asyncio event loop (this process) that reads the load's datagrams
  (the emulator's run, played in real time by `bench/load.py`'s sender process) and
  drops them, draining the socket at each wake-up as the UDP driver does, while an
  aiomqtt client on the same loop publishes as many pose messages as the load has
  cycles (one per object each reference revolution, the real payload bytes, QoS 0)
  to a local mosquitto. CPU of this process per second of the load: the wake-ups,
  reads and MQTT writes alone.
* **payload**: pydantic validating each pose's fields into the contract's
  `PosePayload` and serialising it (``to_json``), CPU per pose times poses per second.
* **solve**: one `scipy.optimize.least_squares` call per cycle (``method="lm"``, an
  analytic Jacobian of two numpy lines, started at the previous cycle's pose) on the
  cycle's planes as the service builds them: the least a fit by the named solver
  costs, without covariance, tracking or diagnostics (`bench/stages.py` times the
  service's whole pose step on the same cycles).
* **sum** of the three against the goal, and beside it the whole service's CPU
  (`bench/load.py`'s measurement, the same load, run right after it).
* **latency** (the seed setup, as `bench/latency.py` measures the service): the bare
  broker round trip, p50, and the same fit of one cycle woken once a revolution (its
  caches as cold as a service's between cycles), p50. A pose's latency is at least
  the fit plus one trip through the broker (a publish and a delivery: what a round
  trip does), so its ratio to the round trip is at least ``1 + fit / RTT``; then
  `bench/latency.py`'s measurement of the service in the same run.

The process hop to the solver, the decoding and assembling, and everything the pose
engine does beyond one fit are the service's, so none of them is in the floor.

Run: .venv/bin/python bench/floor.py [--seconds 3] [--only small|large|latency] [--repeat 2]
"""

from __future__ import annotations

import argparse
import asyncio
import gc
import multiprocessing as mp
import socket
import statistics
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from itertools import cycle, islice
from typing import TypeVar

import aiomqtt
import numpy as np
from host_speed import describe as host_speed
from latency import aiomqtt_messages
from latency import measure as measure_latency
from load import cell, cpu_s, measure, send  # bench/load.py: the loads, sender, service
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation
from stages import LOADS, decoded_batches, received_datagrams  # bench/stages.py

from simulator.emulator import Emulator
from simulator.scenario import Scenario
from wmps_acq.assembler import CycleFrame
from wmps_acq.demo.broker import free_udp_port, local_broker
from wmps_acq.demo.run import default_scenario, demo_config
from wmps_acq.engine.cycle_planes import planes_from_cycle
from wmps_acq.engine.pose_engine import PoseEngine
from wmps_acq.geometry import FloatArray, PlaneSet
from wmps_acq.payloads import PosePayload
from wmps_acq.service.pipeline import Pipeline

T = TypeVar("T")
#: A cycle's planes, its receivers' rows, the previous pose (R, T).
FitProblem = tuple[PlaneSet, FloatArray, FloatArray, FloatArray]
GOALS = {"small": 15.0, "large": 50.0}
MAX_DATAGRAM = 65536
#: The emulated span whose cycles the per-item parts (payload, solve) are timed on.
ITEM_SECONDS = 1.0
#: Residual evaluations a fit may take: the start and one step, all a still body needs
#: from its previous pose (at its default tolerances least_squares takes ~10 here).
FIT_EVALUATIONS = 2


@dataclass
class Cycles:
    """A load's closed object cycles with what the service made of them."""

    posed: list[tuple[CycleFrame, PosePayload]]
    engine: PoseEngine

    @property
    def poses(self) -> list[PosePayload]:
        return [pose for _, pose in self.posed]


def cycles_of(scenario: Scenario, seconds: float) -> Cycles:
    """The load's cycles over ``seconds`` (decoded and assembled as the service does),
    each solved by a fresh service pipeline, with its pose payload."""
    pipeline = Pipeline(
        demo_config(scenario, ("127.0.0.1", 1883), 5005), "floor", live_host_times=False
    )
    frames: list[CycleFrame] = []
    for batch in decoded_batches(received_datagrams(scenario, seconds)):
        for arrival in batch:
            frames += [c for c in pipeline.ingest(arrival) if c.kind == "object"]
    posed = []
    for frame in frames:
        pose = pipeline.builder.pose(pipeline.engine.solve_object(frame.object, frame.index, frame))
        if isinstance(pose, PosePayload):
            posed.append((frame, pose))
    return Cycles(posed, pipeline.engine)


async def _publish(port: int, messages: list[bytes], objects: int, rate_hz: float,
                   until: float) -> int:  # fmt: skip
    """Publish ``objects`` messages at a time, ``rate_hz`` times a second, until ``until``
    (monotonic): cycles of all objects close together, as in the load."""
    sent = 0
    async with aiomqtt.Client("127.0.0.1", port) as client:
        next_burst = time.monotonic()
        while next_burst < until:
            for _ in range(objects):
                await client.publish("floor/pose", messages[sent % len(messages)], qos=0)
                sent += 1
            next_burst += 1.0 / rate_hz
            await asyncio.sleep(max(next_burst - time.monotonic(), 0.0))
    return sent


async def loop_floor(
    scenario: Scenario, seconds: float, broker_port: int, messages: list[bytes], rate_hz: float
) -> tuple[float, int, int]:
    """CPU share of one core of this process receiving the load's datagrams and publishing
    its poses on one event loop; returns it with the datagrams read and messages sent."""
    datagrams = [
        (d.host_time_s, d.processor_id, b"".join(d.frames))
        for d in Emulator(scenario).datagrams(seconds)
    ]
    port = free_udp_port()
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 8 << 20)
    sock.bind(("127.0.0.1", port))
    sock.setblocking(False)
    received = 0

    def readable() -> None:
        nonlocal received
        while True:
            try:
                sock.recvfrom(MAX_DATAGRAM)
            except (BlockingIOError, InterruptedError):
                return
            received += 1

    loop = asyncio.get_running_loop()
    loop.add_reader(sock.fileno(), readable)
    spawn = mp.get_context("spawn")
    start, ready, lag = spawn.Value("d", 0.0), spawn.Event(), spawn.Value("d", 0.0)
    sender = spawn.Process(target=send, args=(datagrams, port, start, ready, lag))
    sender.start()
    await asyncio.to_thread(ready.wait, 60.0)
    await asyncio.sleep(max(start.value - time.monotonic(), 0.0))
    cpu0, wall0 = cpu_s(), time.monotonic()
    objects = len(scenario.objects)
    publishing = asyncio.create_task(_publish(broker_port, messages, objects, rate_hz,
                                              wall0 + seconds))  # fmt: skip
    await asyncio.to_thread(sender.join)
    sent = await publishing
    share = 100.0 * (cpu_s() - cpu0) / (time.monotonic() - wall0)
    loop.remove_reader(sock.fileno())
    sock.close()
    return share, received, sent


def per_item_us(work: Sequence[T], call: Callable[[T], object]) -> float:
    """CPU microseconds of ``call(item)`` per item, the best of 3 passes over them."""
    best = float("inf")
    for _ in range(3):
        t0 = time.process_time()
        for item in work:
            call(item)
        best = min(best, time.process_time() - t0)
    return 1e6 * best / len(work)


def payload_once(fields: dict[str, object]) -> bytes:
    """Validate a pose's fields into the contract model and serialise it."""
    return PosePayload.model_validate(fields).to_json()


def fit_once(problem: FitProblem) -> FloatArray:
    """One least_squares fit of the pose (rotation vector about R0, translation) that puts
    each receiver on its planes, weighted by the rows' a-priori sigma."""
    planes, p_rows, R0, T0 = problem
    n, d = planes.normals, planes.offsets
    w = 1.0 / planes.sigma_theta_rad  # the lever left out: the cost does not depend on it
    p0 = p_rows @ R0.T

    def fun(x: FloatArray) -> FloatArray:
        q = p0 @ Rotation.from_rotvec(x[:3]).as_matrix().T + T0 + x[3:]
        out: FloatArray = w * (np.einsum("ij,ij->i", q, n) + d)
        return out

    def jac(x: FloatArray) -> FloatArray:
        out: FloatArray = w[:, None] * np.hstack([np.cross(p0, n), n])  # small-angle
        return out

    fit = least_squares(fun, np.zeros(6), jac=jac, method="lm", max_nfev=FIT_EVALUATIONS)
    return fit.x


def fit_problems(c: Cycles) -> list[FitProblem]:
    """Each cycle's planes, its receivers' rows and the object's pose of the cycle before."""
    engine = c.engine
    previous: dict[str, tuple[FloatArray, FloatArray]] = {}
    out = []
    for frame, pose in c.posed:
        planes, _ = planes_from_cycle(frame, engine.transmitters, engine.sigma_theta_rad,
                                      engine.period_jitter)  # fmt: skip
        receivers = engine.objects[frame.object].receivers_obj_mm
        if frame.object in previous:
            out.append((planes, receivers[planes.receiver], *previous[frame.object]))
        previous[frame.object] = (np.array(pose.rotation), np.array(pose.position_mm))
    return out


async def latency_floor(
    broker: tuple[str, int], problems: list[FitProblem], rate_hz: float, seconds: float
) -> tuple[float, float]:
    """The p50 (ms) of one fit of a cycle and of the bare broker round trip (a pose-sized
    message, QoS 0), taken in turn a revolution apart, so both see the host as it is."""
    fits, rtts = [], []
    async with aiomqtt.Client(*broker) as sub, aiomqtt.Client(*broker) as pub:
        await sub.subscribe("floor/rtt")
        messages = aiomqtt_messages(sub)
        for problem in islice(cycle(problems), round(seconds * rate_hz / 2)):
            await asyncio.sleep(1.0 / rate_hz)
            t0 = time.perf_counter()
            fit_once(problem)
            fits.append(time.perf_counter() - t0)
            await asyncio.sleep(1.0 / rate_hz)
            t0 = time.perf_counter()
            await pub.publish("floor/rtt", b"x" * 600)  # as bench/latency.py does
            await anext(messages)
            rtts.append(time.perf_counter() - t0)
    return 1e3 * statistics.median(fits), 1e3 * statistics.median(rtts)


def report_latency(broker: tuple[str, int], seconds: float) -> None:
    """The latency floor of the seed setup, then the service's latency in the same run."""
    scenario = Scenario.load(default_scenario())
    rate_hz = min(t.rev_per_s for t in scenario.transmitters)
    problems = fit_problems(cycles_of(scenario, max(seconds, 2.0)))
    fit, rtt = asyncio.run(latency_floor(broker, problems, rate_hz, seconds))
    print(f"latency, seed setup ({problems[0][0].normals.shape[0]} planes a cycle, "
          f"{rate_hz:.0f} cycles/s): broker round trip p50 {rtt:.3f} ms, one fit after a "
          f"revolution's sleep p50 {fit:.3f} ms: floor {(rtt + fit) / rtt:.2f}x the round "
          f"trip (goal <= 2x); the service in the same run:")  # fmt: skip
    asyncio.run(measure_latency(broker, seconds, 0, True, None, False))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=3.0)
    parser.add_argument("--only", choices=[*LOADS, "latency"])
    parser.add_argument("--repeat", type=int, default=1)
    args = parser.parse_args()
    print(host_speed())
    with local_broker() as (broker_port, _):
        for name, (n_tx, n_obj) in LOADS.items():
            if args.only not in (None, name):
                continue
            scenario = cell(n_tx, n_obj)
            cycles = cycles_of(scenario, ITEM_SECONDS)
            messages = [p.to_json() for p in cycles.poses]
            # a cycle per object each revolution of the slowest transmitter (the reference)
            rate_hz = min(t.rev_per_s for t in scenario.transmitters)
            per_second = rate_hz * n_obj
            gc.collect()
            payload_us = per_item_us([p.model_dump() for p in cycles.poses], payload_once)
            problems = fit_problems(cycles)
            fit_us = per_item_us(problems, fit_once)
            print(f"{name} load ({n_tx} tx, {n_obj} objects, {per_second:.0f} cycles/s, "
                  f"{len(messages[0])}-byte poses):")  # fmt: skip
            for k in range(args.repeat):
                loop_pct, received, sent = asyncio.run(
                    loop_floor(scenario, args.seconds, broker_port, messages, rate_hz)
                )
                payload_pct = payload_us * per_second / 1e4
                fit_pct = fit_us * per_second / 1e4
                total = loop_pct + payload_pct + fit_pct
                service = asyncio.run(measure(f"  the service, {name} load", scenario,
                                              args.seconds, ("127.0.0.1", broker_port), True,
                                              None))["cpu_pct"]  # fmt: skip
                print(f"  run {k + 1}: loop {loop_pct:.1f} % ({received} datagrams read, "
                      f"{sent} messages published), payload {payload_pct:.1f} % "
                      f"({payload_us:.0f} us/pose), solve {fit_pct:.1f} % "
                      f"({fit_us:.0f} us/cycle): floor {total:.1f} % of a core, the "
                      f"service {service:.1f} % (goal {GOALS[name]:.0f} %)")  # fmt: skip
        if args.only in (None, "latency"):
            for _ in range(args.repeat):
                report_latency(("127.0.0.1", broker_port), args.seconds)
    print(host_speed())


if __name__ == "__main__":
    main()
