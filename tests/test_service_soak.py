"""A bounded soak: the live service under faults for half a minute, nothing lost, memory flat.

The emulator's production cell (four processors with their own clocks, one of
them unlocked for a second and another restarting mid-run, occlusions,
reflections), with the network made worse: 0.5 % of the frames lost, 0.5 %
duplicated, 0.5 % reordered. Over UDP into the service with its solver
process, out through a real mosquitto to a subscriber. What the reliability
guide asks of such a run:

- every frame and every sweep is accounted for: what the service counts equals
  what was put on the wire, each sweep lands in exactly one of the assembler's
  buckets (used, or why not: duplicate, late, unlocked, unsynced, warm-up, ...),
  and the frames the network lost are the sequence gaps the service reports;
- every pose the service published reaches the subscriber once, in order, with
  no gap in its ``seq``;
- the queues stay short and the memory of both processes stays flat after the
  warm-up. The bound (4 MB over the last two thirds) is coarse, as resident
  memory is: a leak of 100 bytes per sweep here would add ~18 MB, one of 1 kB
  per cycle ~5 MB.
"""

from __future__ import annotations

import asyncio
import contextlib
import gc
import json
from dataclasses import dataclass, field
from pathlib import Path

import pytest

from simulator.emulator import Datagram, Emulator
from simulator.outputs import UdpSink
from simulator.runner import send as send_datagrams
from simulator.scenario import Scenario
from tests.broker import MosquittoBroker, Subscriber
from tests.service_harness import SCENARIOS, free_udp_port, running, service_config
from wmps_acq.payloads import HealthPayload
from wmps_acq.protocol.messages import MessageType
from wmps_acq.service.runner import Service

PLAYED_S = 30.0
#: Memory is sampled from here on (s of the run): the solver's and tracker's first
#: cycles, the clock alignment and the pools of the allocators are in place by then.
SAMPLE_FROM_S = 8.0
SAMPLE_EVERY_S = 1.0
RSS_GROWTH_LIMIT_KB = 4096
#: A queue this long at a sample would mean the service falls behind.
QUEUE_LIMIT = 256
FAULT = 0.005


def _rss_kb(pid: int | str) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    msg = f"no VmRSS for process {pid}"
    raise LookupError(msg)


@dataclass
class _Poses:
    """What the subscriber saw, per object or point, checked as it arrives (nothing kept
    per message: the subscriber runs in the measured process)."""

    received: dict[str, int] = field(default_factory=dict)
    out_of_order: list[tuple[str, int, int]] = field(default_factory=list)

    def add(self, name: str, seq: int) -> None:
        expected = self.received.get(name, 0)
        if seq != expected and len(self.out_of_order) < 20:
            self.out_of_order.append((name, expected, seq))
        self.received[name] = expected + 1


@dataclass
class _Samples:
    service_kb: list[int] = field(default_factory=list)
    worker_kb: list[int] = field(default_factory=list)
    backlog: list[int] = field(default_factory=list)
    outbox: list[int] = field(default_factory=list)


async def _consume(subscriber: Subscriber, poses: _Poses) -> None:
    while True:
        message = await subscriber.messages.get()
        assert isinstance(message.payload, bytes)
        payload = json.loads(message.payload)
        poses.add(payload.get("object") or payload["name"], payload["seq"])


async def _sample(service: Service, samples: _Samples) -> None:
    await asyncio.sleep(SAMPLE_FROM_S)
    while True:
        gc.collect()  # resident memory, not garbage the collector has yet to visit
        worker_pid = getattr(service.solvers[0], "pid", None)
        assert isinstance(worker_pid, int), "the default configuration solves in a process"
        samples.service_kb.append(_rss_kb("self"))
        samples.worker_kb.append(_rss_kb(worker_pid))
        samples.backlog.append(service.backlog)
        samples.outbox.append(len(service.publisher.outbox))
        await asyncio.sleep(SAMPLE_EVERY_S)


def _sweeps_on_the_wire(emulator: Emulator, seconds: float) -> tuple[list[Datagram], int]:
    """The run's datagrams and the SWEEP frames in them (duplicates included)."""
    datagrams = list(emulator.datagrams(seconds))
    sweep = int(MessageType.SWEEP)
    return datagrams, sum(f[3] == sweep for d in datagrams for f in d.frames)


def _growth_kb(series: list[int]) -> int:
    """Growth over the last two thirds of a series of samples."""
    return max(series[len(series) // 3 :]) - series[len(series) // 3]


@pytest.mark.slow
async def test_a_faulty_half_minute_loses_nothing_and_keeps_memory_flat(
    mosquitto: MosquittoBroker,
) -> None:
    cell = Scenario.load(SCENARIOS / "cell-occlusion.toml")
    network = cell.network.model_copy(
        update={
            "drop_probability": FAULT,
            "duplicate_probability": FAULT,
            "reorder_probability": FAULT,
        }
    )
    scenario = cell.model_copy(update={"network": network})
    emulator = Emulator(scenario)
    datagrams, wire_sweeps = _sweeps_on_the_wire(emulator, PLAYED_S)
    sent = emulator.stats
    port = free_udp_port()
    config = service_config(scenario, mosquitto, [{"kind": "udp", "bind": f"127.0.0.1:{port}"}])
    service = Service(config)
    poses, samples = _Poses(), _Samples()
    topics = ["wmps/objects/+/pose", "wmps/points/+"]
    async with (
        Subscriber(mosquitto, topics, client_id="soak-sub") as sub,
        running(service),
    ):
        consumer = asyncio.create_task(_consume(sub, poses))
        sampler = asyncio.create_task(_sample(service, samples))
        sink = await UdpSink("127.0.0.1", port).open([p.id for p in scenario.processors])
        try:
            await send_datagrams(datagrams, [sink])
        finally:
            sink.close()
        sampler.cancel()
        async with asyncio.timeout(20.0):
            while service.pipeline.assembler.stats.sweeps_in < wire_sweeps or service.backlog:  # noqa: ASYNC110
                await asyncio.sleep(0.05)  # polled: the service has no event for "all in"
            await service.publisher.outbox.wait_empty()
            published = service.health().poses_per_object
            while poses.received != published:  # noqa: ASYNC110
                await asyncio.sleep(0.05)  # polled: the subscriber's count is ours
        health: HealthPayload = service.health()
        consumer.cancel()
        for task in (consumer, sampler):
            with contextlib.suppress(asyncio.CancelledError):
                await task

    # every frame on the wire counted once; the lost ones are the sequence gaps
    assert health.frames == sent.frames_sent - sent.frames_lost_network + sent.frames_duplicated
    assert health.crc_errors == 0
    assert sent.frames_lost_network - 4 <= health.lost_frames <= sent.frames_lost_network
    # every sweep received lands in exactly one bucket, and none is dropped unseen
    a = service.pipeline.assembler.stats
    assert a.sweeps_in == wire_sweeps
    buckets = (
        a.sweeps_accepted, a.duplicates, a.late, a.unlocked_discards, a.unsynced_discards,
        a.warmup_discards, a.out_of_window, a.doubted_strobes, a.implausible_periods,
        a.cycle_overflow, a.invalid_sweeps,
        sum(a.unknown_receivers.values()) + a.unknown_receivers_pooled,
    )  # fmt: skip
    assert sum(buckets) == a.sweeps_in, buckets
    # the faults arrived, and were counted where they belong
    assert a.duplicates > 0
    assert a.late > 0
    assert a.unlocked_discards > 0
    assert a.processor_restarts == 1  # processor 3's watchdog reset at 20 s
    assert set(health.queue_drops.values()) == {0}
    assert {"solver", "mqtt"} < health.queue_drops.keys()
    assert health.mqtt is not None
    assert health.mqtt.dropped == 0
    # every published pose and point arrived once, in order, without a gap
    assert poses.out_of_order == []
    assert poses.received == published
    assert min(published.values()) >= 0.9 * 40 * PLAYED_S  # the reference spins at 40 rev/s
    # flat: short queues, and no memory growth after the warm-up
    assert len(samples.service_kb) >= PLAYED_S - SAMPLE_FROM_S - 4
    assert max(samples.backlog) < QUEUE_LIMIT
    assert max(samples.outbox) < QUEUE_LIMIT
    assert _growth_kb(samples.service_kb) < RSS_GROWTH_LIMIT_KB, samples.service_kb
    assert _growth_kb(samples.worker_kb) < RSS_GROWTH_LIMIT_KB, samples.worker_kb
