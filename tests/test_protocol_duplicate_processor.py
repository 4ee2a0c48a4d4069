"""Two senders of one processor id: the first input keeps it, the other's frames are
discarded and counted, once logged; a processor that moved to a new address is taken.

The truth is the emulator's: each sender is an emulated processor 1 (the seed scene,
two seeds: two bodies with one copied processor configuration), and which sender put
each frame on the wire is known. Every decode path is checked against it (frame by
frame, the compiled per-datagram kernel, the vectorised batch path): the messages they
deliver must be exactly the holder's, its sequence counters those of its stream alone.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass

import pytest

from drivers.virtual import VirtualTransport
from simulator.emulator import Emulator
from simulator.scenario import Scenario
from tests.broker import MosquittoBroker
from tests.service_harness import SCENARIOS, service_config
from wmps_acq.protocol import BatchDecoder, FrameAccounting, InputStats, Message, MessageType
from wmps_acq.protocol.datagram import decode_each
from wmps_acq.protocol.stats import HANDOVER_SILENCE_S, ProcessorClaims
from wmps_acq.protocol.stream import StreamFramer, frame_datagram
from wmps_acq.service.runner import Service

SCENARIO = Scenario.load(SCENARIOS / "liu2013.toml")
A, B = "udp:0.0.0.0:5005/10.0.0.7:40001", "udp:0.0.0.0:5005/10.0.0.9:40001"


@dataclass(frozen=True)
class Wire:
    """One datagram: when it arrived, from which source, its frames."""

    host_time_s: float
    source: str
    data: bytes


def _stream(seed: int, source: str, start_s: float, seconds: float) -> list[Wire]:
    """An emulated processor 1 (seed ``seed``) sending from ``source`` from ``start_s``."""
    return [
        Wire(start_s + d.host_time_s, source, b"".join(d.frames))
        for d in Emulator(SCENARIO, seed).datagrams(seconds)
    ]


def _merge(*streams: list[Wire]) -> list[Wire]:
    return sorted((w for s in streams for w in s), key=lambda w: w.host_time_s)


Decoder = Callable[[list[Wire], FrameAccounting], list[Message]]


def _frame_by_frame(wire: list[Wire], accounting: FrameAccounting) -> list[Message]:
    out: list[Message] = []
    stats = InputStats()
    for w in wire:
        accounting.set_time(w.host_time_s)
        for frame in frame_datagram(w.data, stats):
            message = accounting.decode(frame, w.source, stats)
            if message is not None:
                out.append(message)
    return out


def _kernel(wire: list[Wire], accounting: FrameAccounting) -> list[Message]:
    out: list[Message] = []
    stats = InputStats()
    for w in wire:
        accounting.set_time(w.host_time_s)
        for _, messages in decode_each([w.data], w.source, accounting, stats):
            out.extend(messages)
    return out


def _batch(wire: list[Wire], accounting: FrameAccounting) -> list[Message]:
    """Runs of up to 25 consecutive datagrams of one source, decoded in one batch."""
    out: list[Message] = []
    decoders: dict[str, BatchDecoder] = {}
    k = 0
    while k < len(wire):
        j = k
        while j < len(wire) and j - k < 25 and wire[j].source == wire[k].source:
            j += 1
        source = wire[k].source
        decoder = decoders.setdefault(source, BatchDecoder(source, accounting=accounting))
        accounting.set_time(wire[k].host_time_s)
        out.extend(decoder.feed(b"".join(w.data for w in wire[k:j])).messages())
        k = j
    return out


DECODERS = [_frame_by_frame, _kernel, _batch]


def _alone(wire: list[Wire]) -> list[Message]:
    return _frame_by_frame(wire, FrameAccounting())


def _frames(wire: list[Wire]) -> int:
    return sum(len(frame_datagram(w.data, InputStats())) for w in wire)


@pytest.mark.parametrize("decode", DECODERS)
def test_second_sender_of_an_id_is_discarded_counted_and_reported_once(decode: Decoder) -> None:
    """B joins 1 s after A and outlives it by 9 s (its periodic HELLO comes 8 s after A's
    last frame): none of B's frames is delivered or enters A's sequence accounting."""
    first, second = _stream(2013, A, 0.0, 3.0), _stream(7, B, 1.0, 12.0)
    accounting = FrameAccounting()
    delivered = decode(_merge(first, second), accounting)
    assert delivered == _alone(first)
    proc = accounting.processors[1]
    assert (proc.sequence.lost, proc.sequence.stale, proc.sequence.restarts) == (0, 0, 0)
    assert proc.sequence.duplicates == 0
    assert proc.conflict_frames == _frames(second)
    assert proc.conflict_sources == {B: _frames(second)}
    assert proc.as_dict()["source"] == A
    assert proc.source_changes == 0
    events = accounting.take_events()
    assert [(e.kind, e.processor_id, e.source, e.other) for e in events] == [("conflict", 1, A, B)]


@pytest.mark.parametrize("decode", DECODERS)
def test_a_processor_restarted_at_a_new_address_is_taken(decode: Decoder) -> None:
    """A stops at 1.5 s; 4 s later the processor starts again (HELLO seq 0) from a new
    source port: after more than `HANDOVER_SILENCE_S` of silence it is the same one."""
    old = [w for w in _stream(2013, A, 0.0, 3.0) if w.host_time_s < 1.5]
    new = _stream(7, B, 1.5 + HANDOVER_SILENCE_S + 1.0, 3.0)
    accounting = FrameAccounting()
    delivered = decode(old + new, accounting)
    assert delivered == _alone(old) + _alone(new)
    proc = accounting.processors[1]
    assert (proc.source_changes, proc.conflict_frames, proc.as_dict()["source"]) == (1, 0, B)
    assert (proc.sequence.lost, proc.sequence.stale, proc.sequence.duplicates) == (0, 0, 0)
    events = accounting.take_events()
    assert [(e.kind, e.source, e.other) for e in events] == [("moved", B, A)]
    assert events[0].silent_s is not None
    assert events[0].silent_s > HANDOVER_SILENCE_S


@pytest.mark.parametrize("decode", DECODERS)
def test_a_quick_restart_at_a_new_address_is_taken_at_its_next_hello(decode: Decoder) -> None:
    """The new address's start-up HELLO comes only 1 s after the old one's last frame (too
    soon: could be a second processor): its frames wait for its next HELLO (10 s later),
    which takes the id, the old address having stayed silent."""
    old = [w for w in _stream(2013, A, 0.0, 3.0) if w.host_time_s < 1.5]
    new = _stream(7, B, 2.5, 12.0)
    accounting = FrameAccounting()
    delivered = decode(old + new, accounting)
    frames = [f for w in new for f in frame_datagram(w.data, InputStats())]
    hellos = [k for k, f in enumerate(frames) if f[3] == MessageType.HELLO]
    assert len(hellos) == 2  # the start-up one and the periodic one 10 s later
    assert delivered == _alone(old) + _alone(new)[hellos[1] :]
    assert accounting.processors[1].conflict_frames == hellos[1]
    assert [e.kind for e in accounting.take_events()] == ["moved"]


def test_an_id_on_two_serial_ports_is_caught_by_shared_claims() -> None:
    """Serial: one stream per port, so the input is the port; two ports' accountings that
    share one `ProcessorClaims` discard the second port's frames of a held id."""
    claims = ProcessorClaims()
    port1, port2 = FrameAccounting(claims=claims), FrameAccounting(claims=claims)
    framers = {"serial:/dev/ttyUSB0": StreamFramer(), "serial:/dev/ttyUSB1": StreamFramer()}
    first = _stream(2013, "serial:/dev/ttyUSB0", 0.0, 3.0)
    second = _stream(7, "serial:/dev/ttyUSB1", 1.0, 3.0)
    delivered: list[Message] = []
    for w in _merge(first, second):
        accounting = port1 if w.source.endswith("0") else port2
        accounting.set_time(w.host_time_s)
        for frame in framers[w.source].feed(w.data):
            message = accounting.decode(frame, w.source, framers[w.source].stats)
            if message is not None and accounting is port2:
                pytest.fail(f"a frame of the second port was delivered: {message}")
            if message is not None:
                delivered.append(message)
    assert delivered == _alone(first)
    assert port2.processors[1].conflict_frames == _frames(second)
    assert port2.processors[1].as_dict()["source"] == "serial:/dev/ttyUSB0"
    assert [e.other for e in port2.take_events()] == ["serial:/dev/ttyUSB1"]


async def test_transport_logs_the_conflict_once_naming_both_addresses(
    caplog: pytest.LogCaptureFixture,
) -> None:
    """Through a transport: one WARNING names the id and both senders; only A's messages
    are delivered."""
    first = _stream(2013, "10.0.0.7:40001", 0.0, 3.0)
    second = _stream(7, "10.0.0.9:40001", 1.0, 3.0)
    transport = VirtualTransport("duplicate-processor")
    delivered: list[Message] = []
    with caplog.at_level(logging.WARNING, logger="drivers.queued"):
        async with transport:
            for w in _merge(first, second):
                transport.inject(w.data, w.source)
                while transport._raw or transport._ready:
                    arrival = await transport.recv()
                    assert arrival is not None
                    delivered.extend(arrival.messages)
    assert delivered == _alone(first)
    lines = [r.getMessage() for r in caplog.records if "processor 1 " in r.getMessage()]
    assert len(lines) == 1
    assert "10.0.0.7:40001" in lines[0]
    assert "10.0.0.9:40001" in lines[0]


async def test_the_service_holds_each_processor_id_across_all_its_inputs(
    mosquitto: MosquittoBroker,
) -> None:
    """Two serial-like inputs of one service (stream framing, one source each): the
    second one's frames of processor 1 are discarded, where each input's own accounting
    would have taken both streams."""
    first = _stream(2013, "serial:/dev/ttyUSB0", 0.0, 2.0)
    second = _stream(7, "serial:/dev/ttyUSB1", 0.5, 2.0)
    port1 = VirtualTransport("claims-port-1", framing="stream")
    port2 = VirtualTransport("claims-port-2", framing="stream")
    config = service_config(SCENARIO, mosquitto, [{"kind": "udp", "bind": "127.0.0.1:0"}])
    Service(config, transports=[port1, port2])
    delivered: dict[str, list[Message]] = {"0": [], "1": []}
    async with port1, port2:
        for w in _merge(first, second):
            port = port1 if w.source.endswith("0") else port2
            port.inject(w.data, w.source)
            while port._raw or port._ready:
                arrival = await port.recv()
                assert arrival is not None
                delivered[w.source[-1]].extend(arrival.messages)
    assert delivered["0"] == _alone(first)
    assert delivered["1"] == []
    assert port2.accounting.processors[1].conflict_frames == _frames(second)
