"""Pose latency: last sweep of a cycle in -> pose at a subscriber, against the broker RTT.

The emulator (``wmps-acq sim``, its own process) plays the seed paper's setup
over UDP; the service runs in this process; a subscriber in a process of its
own (as on the shop floor: a subscriber does not share the service's event
loop) timestamps every pose on the machine's one monotonic clock. For each
cycle closed complete, latency is the time from the arrival (host receive
time) of its last sweep to the pose's delivery. In the same run that process
also measures the bare broker round trip (publish -> the same broker -> back
to it). Goal (issue 5): p50 <= 2x the broker RTT, p99 < 10 ms.
A third process, doing nothing but sleeping 1 ms at a time, measures how
late the machine itself wakes a process up (a virtual machine's vCPUs are
preempted by its host): its stalls bound what p99 can show.
``--in-process`` keeps the subscriber and the round trip on the service's
event loop instead (how this was measured before; their work then competes
with the service's).

Run: .venv/bin/python bench/latency.py [--seconds 10] [--qos 0] [--no-tracking] [--workers N]
     [--in-process]
"""

from __future__ import annotations

import argparse
import asyncio
import json
import sys
import time
from typing import Any

import aiomqtt
import numpy as np
from host_speed import describe as host_speed

from drivers.udp import parse_host_port
from simulator.scenario import Scenario
from wmps_acq.assembler import CycleFrame
from wmps_acq.demo.broker import free_udp_port, local_broker
from wmps_acq.demo.run import DEMO_PREFIX, default_scenario, demo_config
from wmps_acq.payloads import PosePayload
from wmps_acq.service.runner import Service
from wmps_acq.service.solving import SolvedBatch

RTT_SAMPLES_PER_S = 20
#: The stall probe's sleep, and the lateness beyond it that counts as a stall.
PROBE_SLEEP_S = 1e-3
STALL_S = 5e-3


#: Per timed pose: host times of cycle closed, solve batch started, pose built (monotonic s).
Stamps = dict[tuple[str, int], tuple[float, float, float]]


def instrument(service: Service) -> Stamps:
    """(object, seq) -> (cycle closed, its solve batch started, pose built), complete cycles.

    Wraps each solver's `solve` (in this process: the times it returns come from the
    worker, on the machine's one monotonic clock)."""
    stamps: Stamps = {}
    for solver in service.solvers:
        solve = solver.solve

        async def timed(cycles: list[CycleFrame], solve: Any = solve) -> SolvedBatch:
            closed = {(c.object, c.index): (c.host_closed_s, c.complete) for c in cycles}
            batch: SolvedBatch = await solve(cycles)
            for m in batch.messages:
                host_closed, complete = closed[(m.name, m.cycle)]
                if m.kind == "pose" and complete:
                    seq = json.loads(m.payload)["seq"]
                    stamps[(m.name, seq)] = (host_closed, batch.started_s, m.built_s)
            return batch

        solver.solve = timed  # type: ignore[method-assign]
    return stamps


async def pose_latencies(
    broker: tuple[str, int], qos: int, stamps: Stamps, out: list[tuple[float, float, float]]
) -> None:
    """Per pose: (queued for the solver, solving, built -> delivered) in seconds, with the
    subscriber on this event loop (``--in-process``)."""
    async with aiomqtt.Client(*broker) as client:
        await client.subscribe(f"{DEMO_PREFIX}/objects/+/pose", qos=qos)
        async for message in client.messages:
            now = time.monotonic()
            assert isinstance(message.payload, bytes)
            pose = PosePayload.model_validate_json(message.payload)
            _match(stamps, pose.object, pose.seq, now, out)


def _match(
    stamps: Stamps, name: str, seq: int, delivered: float, out: list[tuple[float, float, float]]
) -> None:
    stamp = stamps.pop((name, seq), None)
    if stamp is not None:
        closed, started, built = stamp
        out.append((started - closed, built - started, delivered - built))


async def broker_rtts(broker: tuple[str, int], qos: int, seconds: float, out: list[float]) -> None:
    async with aiomqtt.Client(*broker) as sub, aiomqtt.Client(*broker) as pub:
        await sub.subscribe("bench/rtt", qos=qos)
        messages = aiomqtt_messages(sub)
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            sent = time.monotonic()
            await pub.publish("bench/rtt", b"x" * 600, qos=qos)  # about a pose's size
            await anext(messages)
            out.append(time.monotonic() - sent)
            await asyncio.sleep(1.0 / RTT_SAMPLES_PER_S)


async def aiomqtt_messages(client: aiomqtt.Client) -> Any:
    async for message in client.messages:
        yield message


async def subscriber(broker: tuple[str, int], qos: int, seconds: float) -> None:
    """The subscriber process: ``ready`` once subscribed, then a JSON line per pose
    ``[object, seq, t]`` (delivery, monotonic s) while measuring the round trip; at the
    end ``{"rtt": [...]}``."""
    rtts: list[float] = []

    async def poses(client: aiomqtt.Client) -> None:
        async for message in client.messages:
            now = time.monotonic()
            assert isinstance(message.payload, bytes)
            pose = PosePayload.model_validate_json(message.payload)
            sys.stdout.write(json.dumps([pose.object, pose.seq, now]) + "\n")
            sys.stdout.flush()

    async with aiomqtt.Client(*broker) as client:
        await client.subscribe(f"{DEMO_PREFIX}/objects/+/pose", qos=qos)
        print("ready", flush=True)
        async with asyncio.TaskGroup() as group:
            listening = group.create_task(poses(client))
            await broker_rtts(broker, qos, seconds, rtts)
            listening.cancel()
    print(json.dumps({"rtt": rtts}), flush=True)


async def _read_subscriber(
    lines: asyncio.StreamReader, stamps: Stamps, out: list[tuple[float, float, float]],
    rtts: list[float],
) -> None:
    while line := await lines.readline():
        item = json.loads(line)
        if isinstance(item, dict):
            rtts += item["rtt"]
        else:
            _match(stamps, item[0], item[1], item[2], out)


def stall_probe(seconds: float) -> None:
    """The stall probe's process: sleep `PROBE_SLEEP_S` at a time for ``seconds``, then
    print ``{"late": [...]}``, each wake-up's lateness (s)."""
    late: list[float] = []
    end = time.monotonic() + seconds
    while (now := time.monotonic()) < end:
        time.sleep(PROBE_SLEEP_S)
        late.append(time.monotonic() - now - PROBE_SLEEP_S)
    print(json.dumps({"late": late}), flush=True)


def percentiles(values: list[float]) -> tuple[float, float]:
    a = np.array(values) * 1e3
    return float(np.percentile(a, 50)), float(np.percentile(a, 99))


async def measure(
    broker: tuple[str, int],
    seconds: float,
    qos: int,
    tracking: bool,
    workers: int | None,
    in_process: bool,
) -> None:
    scenario = Scenario.load(default_scenario())
    udp_port = free_udp_port()
    config = demo_config(scenario, broker, udp_port)
    config = config.model_copy(update={
        "mqtt": config.mqtt.model_copy(update={"qos": qos}),
        "tracking": config.tracking.model_copy(update={"enabled": tracking}),
        "solver": config.solver.model_copy(
            update={} if workers is None else {"workers": workers}
        ),
    })  # fmt: skip
    service = Service(config)
    stamps = instrument(service)
    stop = asyncio.Event()
    latencies: list[tuple[float, float, float]] = []
    rtts: list[float] = []
    async with asyncio.TaskGroup() as group:
        serving = group.create_task(service.run(stop))
        await service.ready.wait()
        await service.publisher.wait_connected()
        if in_process:
            listener = group.create_task(pose_latencies(broker, qos, stamps, latencies))
        else:
            child = await asyncio.create_subprocess_exec(
                sys.executable, __file__, "--subscriber", f"{broker[0]}:{broker[1]}",
                "--seconds", str(seconds), "--qos", str(qos), stdout=asyncio.subprocess.PIPE,
            )  # fmt: skip
            assert child.stdout is not None
            assert (await child.stdout.readline()).strip() == b"ready"
            listener = group.create_task(_read_subscriber(child.stdout, stamps, latencies, rtts))
        probe = await asyncio.create_subprocess_exec(
            sys.executable, __file__, "--stall-probe", "--seconds", str(seconds),
            stdout=asyncio.subprocess.PIPE,
        )  # fmt: skip
        emulator = await asyncio.create_subprocess_exec(
            sys.executable, "-m", "wmps_acq.cli", "sim", str(default_scenario()),
            "--udp", f"127.0.0.1:{udp_port}", "--seconds", str(seconds),
            stdout=asyncio.subprocess.DEVNULL,
        )  # fmt: skip
        if in_process:
            await broker_rtts(broker, qos, seconds, rtts)
            await emulator.wait()
            listener.cancel()
        else:
            await emulator.wait()
            await listener  # the subscriber ends after its round trips: every pose is in
            await child.wait()
        stop.set()
        await serving
    probed, _ = await probe.communicate()
    late: list[float] = json.loads(probed)["late"]
    totals = [sum(x) for x in latencies]
    p50, p99 = percentiles(totals)
    r50, r99 = percentiles(rtts)
    where = "on the service's event loop" if in_process else "in its own process"
    print(f"poses timed: {len(latencies)} (complete cycles), broker RTT samples: {len(rtts)}; "
          f"subscriber {where}")
    print(f"{'':32}{'p50 ms':>10}{'p99 ms':>10}")
    print(f"{'pose latency':32}{p50:10.3f}{p99:10.3f}")
    for k, part in enumerate(("  closed -> solve starts", "  solving (batch, to this pose)",
                              "  built -> subscriber")):  # fmt: skip
        q50, q99 = percentiles([x[k] for x in latencies])
        print(f"{part:32}{q50:10.3f}{q99:10.3f}")
    print(f"{'broker round trip':32}{r50:10.3f}{r99:10.3f}")
    print(f"p50 ratio to broker RTT: {p50 / r50:.2f} (goal <= 2); p99 {p99:.2f} ms (goal < 10)")
    stalls = sorted(v for v in late if v > STALL_S)
    print(f"machine: a process sleeping {1e3 * PROBE_SLEEP_S:g} ms at a time woke "
          f"{len(stalls)} times of {len(late)} more than {1e3 * STALL_S:g} ms late"
          + (f", at worst {1e3 * stalls[-1]:.1f} ms" if stalls else ""))  # fmt: skip
    worst = sorted(range(len(totals)), key=totals.__getitem__)[-3:]
    print("slowest: " + ", ".join(
        "/".join(f"{1e3 * v:.1f}" for v in latencies[i]) + " ms" for i in reversed(worst)
    ))  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=10.0)
    parser.add_argument("--qos", type=int, default=0, choices=[0, 1])
    parser.add_argument("--broker", metavar="HOST:PORT", help="an existing broker")
    parser.add_argument(
        "--no-tracking", action="store_true", help="[tracking] enabled = false (its latency share)"
    )
    parser.add_argument(
        "--workers", type=int, help="[solver] workers (default: the configuration's; 0: thread)"
    )
    parser.add_argument(
        "--in-process", action="store_true",
        help="the subscriber and the round trip on the service's event loop",
    )
    parser.add_argument("--subscriber", metavar="HOST:PORT", help=argparse.SUPPRESS)
    parser.add_argument("--stall-probe", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.stall_probe:  # the child process of a measurement
        stall_probe(args.seconds)
        return
    if args.subscriber:  # the child process of a measurement
        asyncio.run(subscriber(parse_host_port(args.subscriber), args.qos, args.seconds))
        return
    options = (args.seconds, args.qos, not args.no_tracking, args.workers, args.in_process)
    print(host_speed())
    if args.broker:
        asyncio.run(measure(parse_host_port(args.broker, default_port=1883), *options))
    else:
        with local_broker() as (port, description):
            print(f"broker: {description}")
            asyncio.run(measure(("127.0.0.1", port), *options))
    print(host_speed())


if __name__ == "__main__":
    main()
