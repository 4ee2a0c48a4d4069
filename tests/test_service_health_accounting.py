"""The health counters against injected truth: each fault counted once, where it belongs.

The emulator's seed setup is decoded by the service's own input path (a virtual
transport, datagram framing) and fed to a `Pipeline`, with the emulated host times
(deterministic: the same input closes the same cycles); the health report is composed
from them as the live service composes it. Into the clean run go faults in known
numbers; the report must count each exactly once, and the sums must balance: frames
received are the valid ones put on the wire, what the sequence numbers miss is what
never arrived whole, and every sweep received is in a cycle or in one discard bucket.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

from drivers.virtual import VirtualTransport
from simulator.emulator import Emulator
from simulator.scenario import Scenario
from tests.service_harness import SCENARIOS, offline_config
from wmps_acq.assembler import AssemblerStats, CycleFrame
from wmps_acq.engine.pose_engine import EngineStats
from wmps_acq.payloads import HealthPayload, PublisherStats
from wmps_acq.protocol import Hello, Sweep, encode_message
from wmps_acq.protocol.decode import decode_frame
from wmps_acq.protocol.stats import MAX_PROCESSORS
from wmps_acq.service.health import compose_health
from wmps_acq.service.pipeline import Pipeline

PLAYED_S = 3.0
PEER = "10.0.0.1:5005"


@dataclass(frozen=True)
class Sent:
    """One datagram on the wire and, as the truth, the whole valid frames in it."""

    host_time_s: float
    data: bytes
    valid: list[bytes]


SCENARIO = Scenario.load(SCENARIOS / "liu2013.toml")
CONFIG = offline_config(SCENARIO)


def _clean() -> list[Sent]:
    datagrams = Emulator(SCENARIO).datagrams(PLAYED_S)
    return [Sent(d.host_time_s, b"".join(d.frames), list(d.frames)) for d in datagrams]


def _seq(frame: bytes) -> int:
    return int.from_bytes(frame[6:8], "little")


def _sweeps(frames: list[bytes]) -> int:
    return sum(isinstance(decode_frame(f), Sweep) for f in frames)


async def _decoded(wire: list[Sent]) -> tuple[HealthPayload, AssemblerStats, list[CycleFrame]]:
    """The health report of ``wire`` once every cycle is closed and solved, the
    assembler's counters and the cycles."""
    pipeline = Pipeline(CONFIG, "run-under-test", live_host_times=False)
    transport = VirtualTransport("health-accounting")
    cycles: list[CycleFrame] = []
    async with transport:
        for sent in wire:
            transport.inject(sent.data, PEER)
            if not sent.valid:  # nothing to deliver: recv would wait for the next datagram
                continue
            arrival = await transport.recv()
            assert arrival is not None
            assert arrival.frames == sent.valid
            cycles += pipeline.ingest(dataclasses.replace(arrival, host_time_s=sent.host_time_s))
        cycles += pipeline.flush()
    pipeline.solve(cycles)
    health = compose_health(
        run_id="run-under-test", uptime_s=PLAYED_S, transports=[transport],
        assembler=pipeline.assembler.stats, engine=pipeline.engine.stats, publisher=None,
        queue_drops={}, stage_errors={},
    )  # fmt: skip
    return health, pipeline.assembler.stats, cycles


def _processor(health: HealthPayload, pid: int) -> dict[str, Any]:
    stats = health.processors[str(pid)]["virtual:health-accounting"]
    assert isinstance(stats, dict)
    return stats


def _periodic_hello(wire: list[Sent]) -> Sent:
    """Make the first HEARTBEAT after 1 s a HELLO with its seq (the every-10-s HELLO,
    which a 3 s run has not reached), sent with the next datagram's frames (a HELLO
    followed by SWEEPs); that datagram."""
    k = next(k for k, s in enumerate(wire) if s.host_time_s > 1.0 and s.valid[0][3] == 0x20)
    heartbeat, after = wire[k], wire.pop(k + 1)
    assert len(heartbeat.valid) == 1
    hello = encode_message(Hello(1, 0x0100, 100_000_000, 6), _seq(heartbeat.valid[0]))
    frames = [hello, *after.valid]
    wire[k] = Sent(after.host_time_s, b"".join(frames), frames)
    return wire[k]


async def test_a_duplicated_periodic_hello_is_counted_as_duplicates_not_lost_frames() -> None:
    """The network repeats the periodic HELLO alone (after the rest of its datagram), and
    later its whole datagram: three duplicate frames, nothing lost, no restart."""
    wire = _clean()
    sent = _periodic_hello(wire)
    k = wire.index(sent)
    hello = sent.valid[0]
    wire.insert(k + 1, Sent(sent.host_time_s + 1e-4, hello, [hello]))
    wire.insert(k + 3, Sent(wire[k + 2].host_time_s + 1e-4, sent.data, sent.valid))
    health, _, _ = await _decoded(wire)
    processor = _processor(health, 1)
    assert health.frames == sum(len(s.valid) for s in wire)
    assert (health.lost_frames, processor["lost"]) == (0, 0)
    assert (processor["duplicates"], processor["restarts"]) == (1 + len(sent.valid), 0)


def _corrupt(frame: bytes) -> bytes:
    return frame[:-1] + bytes([frame[-1] ^ 0xFF])


async def test_each_fault_on_the_wire_is_counted_once_and_the_sums_balance() -> None:
    """Bad CRCs, truncated and lost datagrams, junk, duplicates and a receiver the
    configuration does not know, three each, in separate datagrams of several frames."""
    wire = _clean()
    chosen = [k for k in range(10, len(wire) - 10, 6) if len(wire[k].valid) >= 2][:15]
    crc, cut, lost, dup, unknown = (chosen[i::5] for i in range(5))
    faulty: list[Sent] = []
    for k, sent in enumerate(wire):
        frames = sent.valid
        if k in lost:
            continue
        if k in crc:  # the last frame's CRC: the frames before it are delivered
            data = b"".join([*frames[:-1], _corrupt(frames[-1])])
            faulty.append(Sent(sent.host_time_s, data, frames[:-1]))
        elif k in cut:  # ends inside its last frame
            faulty.append(Sent(sent.host_time_s, sent.data[:-5], frames[:-1]))
        elif k in unknown:  # the last SWEEP re-sent as from a channel nobody wired
            sweep = decode_frame(frames[-1])
            assert isinstance(sweep, Sweep)
            stray = encode_message(dataclasses.replace(sweep, channel=77), _seq(frames[-1]))
            frames = [*frames[:-1], stray]
            faulty.append(Sent(sent.host_time_s, b"".join(frames), frames))
        else:
            faulty.append(sent)
        if k in dup:
            faulty.append(Sent(sent.host_time_s + 1e-4, sent.data, frames))
            faulty.append(Sent(sent.host_time_s + 1e-4, bytes(range(1, 41)), []))  # junk
    health, a, cycles = await _decoded(faulty)
    processor = _processor(health, 1)
    by_input = health.inputs["virtual:health-accounting"]["inputs"]
    assert isinstance(by_input, dict)
    [counters] = by_input.values()
    assert isinstance(counters, dict)
    on_wire = sum(len(s.valid) for s in wire)
    missing = 3 + 3 + sum(len(wire[k].valid) for k in lost)  # bad CRC, cut, lost datagrams
    copies = sum(len(wire[k].valid) for k in dup)
    assert health.frames == on_wire - missing + copies == sum(len(s.valid) for s in faulty)
    assert (health.crc_errors, health.lost_frames, processor["lost"]) == (3, missing, missing)
    assert (counters["truncated"], counters["no_sync"], counters["datagrams"]) == (
        3, 3, len(faulty)
    )  # fmt: skip
    assert (processor["duplicates"], processor["late"], processor["restarts"]) == (copies, 0, 0)
    # every sweep received is in one cycle or in one discard bucket
    sweeps_in = sum(_sweeps(s.valid) for s in faulty)
    assert a.sweeps_in == sweeps_in
    assert a.unknown_receivers == {1: 3}
    assert a.duplicates + a.late == sum(_sweeps(wire[k].valid) for k in dup)
    assert a.sweeps_accepted == sum(c.n_sweeps for c in cycles)
    assert a.sweeps_accepted + a.duplicates + a.late + a.warmup_discards + 3 == sweeps_in
    assert sum(health.sweeps_per_transmitter.values()) == sweeps_in - 3
    # every cycle is a pose or an insufficient cycle
    assert a.cycles_complete + a.cycles_deadline == len(cycles)
    posed = health.poses_per_object.get("target", 0)
    assert posed + health.insufficient_cycles_per_object.get("target", 0) == len(cycles)


async def test_queue_drops_holds_every_bounded_queue() -> None:
    """An input whose queue overflowed and an outbox that dropped: both in `queue_drops`
    beside the solver queue's (it held the solver queue's alone: the contract's one place
    for queue drops said nothing of the others)."""
    async with VirtualTransport("full", queue_limit=3) as transport:
        for sent in _clean()[:5]:
            transport.inject(sent.data, PEER)
        await transport.close()
        assert sum([len(a.frames) async for a in transport]) > 0
    publisher = PublisherStats(
        connected=False, published=10, dropped=4, reconnects=0, publish_errors=1, outbox_depth=6
    )
    health = compose_health(
        run_id="run-under-test", uptime_s=1.0, transports=[transport],
        assembler=AssemblerStats(), engine=EngineStats(), publisher=publisher,
        queue_drops={"solver": 1}, stage_errors={},
    )  # fmt: skip
    assert health.queue_drops == {"solver": 1, "mqtt": 4, "input virtual:full": 2}


async def test_a_flood_of_processor_ids_is_reported_once_per_processor() -> None:
    """A HELLO from each of 300 processor ids (a misconfigured neighbour, junk with valid
    CRCs): the input tracks the first `MAX_PROCESSORS` and counts the rest untracked, and
    the report holds each tracked processor's counters once, under ``processors``: they
    stood under the input's entry too, doubling a ~130 kB report and its composition."""
    transport = VirtualTransport("health-accounting")
    flood = [encode_message(Hello(pid, 0x0100, 100_000_000, 6), 0) for pid in range(300)]
    async with transport:
        for frame in flood:
            transport.inject(frame, PEER)
            assert await transport.recv() is not None
    health = compose_health(
        run_id="run-under-test", uptime_s=1.0, transports=[transport],
        assembler=AssemblerStats(), engine=EngineStats(), publisher=None,
        queue_drops={}, stage_errors={},
    )  # fmt: skip
    text = health.to_json().decode()
    assert len(health.processors) == MAX_PROCESSORS
    assert health.inputs["virtual:health-accounting"]["untracked_frames"] == 300 - MAX_PROCESSORS
    assert all(text.count(f'"processor_id":{pid},') == 1 for pid in range(MAX_PROCESSORS))
    assert _processor(health, 17)["frames"] == {"hello": 1}
