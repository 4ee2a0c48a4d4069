"""The emulator's outputs: UDP, pty (never blocking), recording file, truth file, CLI."""

from __future__ import annotations

import asyncio
import json
import math
import os
import select
import tomllib
from pathlib import Path
from typing import Any

import numpy as np
import pytest

import simulator.emulator as emulator_module
from drivers.recording import RecordingReader
from drivers.virtual import VirtualTransport
from simulator import Datagram, Emulator, Scenario
from simulator.outputs import (
    SERIAL_QUEUE_BYTES,
    PtyPort,
    RecordingSink,
    SerialPort,
    UdpSink,
    VirtualSink,
)
from simulator.runner import run
from wmps_acq.cli import main
from wmps_acq.config import load_config

SEED_SCENARIO = Path(__file__).resolve().parents[1] / "simulator" / "scenarios" / "liu2013.toml"


def _two_processors() -> Scenario:
    """The seed scenario with receivers 4-6 moved to a second processor."""
    data: dict[str, Any] = tomllib.loads(SEED_SCENARIO.read_text())
    data["processors"].append({"id": 2, "clock_offset_s": 55.0})
    for r in data["objects"][0]["receivers"][3:]:
        r["processor"] = 2
    return Scenario.from_dict(data)


class _Collector(asyncio.DatagramProtocol):
    def __init__(self) -> None:
        self.received: list[tuple[bytes, tuple[str, int]]] = []
        self.count = 0
        self.enough = asyncio.Event()
        self.expected = 0

    def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
        self.received.append((data, addr))
        if len(self.received) >= self.expected:
            self.enough.set()


async def test_udp_one_socket_per_processor_every_datagram_arrives() -> None:
    emu = Emulator(_two_processors(), seed=1)
    expected = list(emu.datagrams(0.5))
    loop = asyncio.get_running_loop()
    collector = _Collector()
    collector.expected = len(expected)
    transport, _ = await loop.create_datagram_endpoint(
        lambda: collector, local_addr=("127.0.0.1", 0)
    )
    host, port = transport.get_extra_info("sockname")[:2]
    sink = await UdpSink(host, port).open([1, 2])
    try:
        sent = await run(emu, [sink], seconds=0.5, fast=True)
        await asyncio.wait_for(collector.enough.wait(), 5.0)
    finally:
        sink.close()
        transport.close()
    assert sent == len(expected)
    assert sorted(d for d, _ in collector.received) == sorted(b"".join(d.frames) for d in expected)
    by_source: dict[tuple[str, int], set[int]] = {}
    for data, addr in collector.received:
        by_source.setdefault(addr, set()).add(int.from_bytes(data[8:10], "little"))  # processor id
    assert len(by_source) == 2
    assert sorted(sorted(p) for p in by_source.values()) == [[1], [2]]


async def test_virtual_sink_feeds_the_in_process_transport() -> None:
    emu = Emulator(_two_processors(), seed=2)
    expected = sum(len(d.frames) for d in emu.datagrams(0.3))
    sink = VirtualSink("sim-test")
    async with VirtualTransport("sim-test", framing="datagram") as transport:
        await run(emu, [sink], seconds=0.3, fast=True)
        messages = 0
        async with asyncio.timeout(5.0):
            while messages < expected:
                arrival = await transport.recv()
                assert arrival is not None
                messages += len(arrival.messages)
    assert messages == expected
    assert sink.undelivered == 0
    assert VirtualSink("nobody").undelivered == 0


class _TimedSink:
    def __init__(self) -> None:
        self.sent: list[tuple[float, float]] = []

    def send(self, datagram: Datagram) -> None:
        self.sent.append((asyncio.get_running_loop().time(), datagram.host_time_s))

    def close(self) -> None:
        pass


async def test_real_time_runner_never_sends_early() -> None:
    emu = Emulator(Scenario.load(SEED_SCENARIO))
    sink = _TimedSink()
    loop = asyncio.get_running_loop()
    start = loop.time()
    await run(emu, [sink], seconds=0.4, speed=4.0, clock=loop.time)
    assert len(sink.sent) > 20
    for wall, host in sink.sent:
        assert wall - start >= host / 4.0 - 1e-3


def _read_available(fd: int, want: int, timeout_s: float = 5.0) -> bytes:
    data = b""
    while len(data) < want:
        ready, _, _ = select.select([fd], [], [], timeout_s)
        if not ready:
            break
        data += os.read(fd, 65536)
    return data


def test_pty_carries_the_byte_stream() -> None:
    emu = Emulator(Scenario.load(SEED_SCENARIO))
    datagrams = list(emu.datagrams(0.3))
    stream = b"".join(f for d in datagrams for f in d.frames)
    pty = PtyPort()
    reader = os.open(pty.slave_name, os.O_RDONLY | os.O_NOCTTY | os.O_NONBLOCK)
    sink = pty.sink()
    try:
        for d in datagrams:
            sink.send(d)
        assert _read_available(reader, len(stream)) == stream
    finally:
        sink.close()
        os.close(reader)
        pty.close()
    assert sink.dropped_bytes == 0


def test_serial_port_url_carries_the_byte_stream() -> None:
    emu = Emulator(Scenario.load(SEED_SCENARIO))
    datagrams = list(emu.datagrams(0.2))
    stream = b"".join(f for d in datagrams for f in d.frames)
    port = SerialPort("loop://", 921600)
    port.link.timeout = 2.0
    sink = port.sink()
    try:
        for d in datagrams:
            sink.send(d)
        received = port.link.read(len(stream))
    finally:
        sink.close()
        port.close()
    assert received == stream


def test_pty_without_reader_drops_instead_of_blocking() -> None:
    """Reliability guide: writing a full pty from the event loop deadlocks; here send
    only queues, the queue is bounded, and close gives up on a reader that never comes."""
    pty = PtyPort()
    sink = pty.sink()
    frame = b"\xa5\x5a" + bytes(1022)
    big = Datagram(0.0, 1, [frame] * 64)  # 64 KiB per send
    try:
        for _ in range(2 * SERIAL_QUEUE_BYTES // (64 * 1024) + 4):
            sink.send(big)
    finally:
        sink.close(timeout_s=0.5)
        pty.close()
    assert sink.dropped_bytes > 0
    assert sink.written_bytes < 2 * SERIAL_QUEUE_BYTES


def test_recording_keeps_every_frame_in_order(tmp_path: Path) -> None:
    emu = Emulator(_two_processors(), seed=3)
    expected = list(emu.datagrams(0.5))
    path = tmp_path / "sim.wrec"
    sink = RecordingSink(str(path), {"scenario": "liu2013"})
    for d in expected:
        sink.send(d)
    sink.close()
    reader = RecordingReader(path)
    assert reader.header == {"scenario": "liu2013"}
    frames = list(reader)
    assert [f.frame for f in frames] == [f for d in expected for f in d.frames]
    assert [f.source for f in frames] == [
        f"sim/processor{d.processor_id}" for d in expected for _ in d.frames
    ]
    times = np.array([f.host_time_s for f in frames])
    assert np.all(np.diff(times) >= 0)
    np.testing.assert_allclose(
        np.diff(times), np.diff([d.host_time_s for d in expected for _ in d.frames]), atol=1e-9
    )


def test_cli_fast_run_writes_recording_and_truth(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    rec, truth = tmp_path / "r.wrec", tmp_path / "t.jsonl"
    status = main(
        [
            "sim",
            str(SEED_SCENARIO),
            "--fast",
            "--seconds",
            "1",
            "--record",
            str(rec),
            "--truth",
            str(truth),
        ]
    )
    assert status == 0
    assert "liu2013:" in capsys.readouterr().err
    frames = list(RecordingReader(rec))
    assert len(frames) > 300
    lines = [json.loads(line) for line in truth.read_text().splitlines()]
    assert lines[0]["kind"] == "header"
    assert lines[0]["objects"]["target"]["receivers"][0] == [1, 1]
    poses = [p for p in lines[1:] if p["object"] == "target"]
    assert len(poses) == 51  # 50 Hz over [0, 1] s
    emu = Emulator(Scenario.load(SEED_SCENARIO))
    for p in poses[::10]:
        R, T = emu.truth.pose_at("target", p["t"])
        np.testing.assert_allclose(p["position_mm"], T, atol=1e-9)
        np.testing.assert_allclose(p["rotation"], R, atol=1e-12)


def test_cli_user_errors_exit_2(tmp_path: Path) -> None:
    assert main(["sim", str(tmp_path / "missing.toml")]) == 2
    bad = tmp_path / "bad.toml"
    bad.write_text(
        SEED_SCENARIO.read_text().replace('format = "wmps-sim/1"', 'format = "wmps-sim/9"')
    )
    assert main(["sim", str(bad)]) == 2
    assert main(["sim", str(SEED_SCENARIO), "--udp", "nowhere", "--seconds", "0.1"]) == 2
    unwritable = str(tmp_path / "no-such-dir" / "truth.jsonl")  # was a traceback
    assert main(["sim", str(SEED_SCENARIO), "--seconds", "0.1", "--truth", unwritable]) == 2


@pytest.mark.parametrize("name", ["liu2013", "cell-occlusion", "scale-bar"])
def test_written_service_config_is_valid_and_matches(name: str, tmp_path: Path) -> None:
    scenario = SEED_SCENARIO.parent / f"{name}.toml"
    config_path = tmp_path / "service.toml"
    args = ["sim", str(scenario), "--fast", "--seconds", "0.1", "--write-config", str(config_path)]
    assert main([*args, "--udp", "127.0.0.1:5999"]) == 0
    config = load_config(config_path)
    sc = Scenario.load(scenario)
    assert [t.id for t in config.transmitters] == [t.id for t in sc.transmitters]
    assert [t.speed_rpm for t in config.transmitters] == [60 * t.rev_per_s for t in sc.transmitters]
    bodies = [o for o in sc.objects if len(o.receivers) >= 3]
    assert [o.name for o in config.objects] == [o.name for o in bodies]
    points = [(p.processor, p.channel) for p in config.points]
    assert points == [
        (r.processor, r.channel) for o in sc.objects if len(o.receivers) < 3 for r in o.receivers
    ]
    for got, want in zip(config.objects, bodies, strict=True):
        np.testing.assert_array_equal(
            [r.position_mm for r in got.receivers], [r.position_mm for r in want.receivers]
        )
    assert config.inputs[0].kind == "udp"
    assert config.solver.period_jitter_ppm == pytest.approx(1e6 * sc.transmitters[0].rate_jitter)


def test_a_long_emulation_forgets_its_old_strobes_and_sends_the_same(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """The strobe schedules keep only what the next chunk needs (a demo left running must
    not grow), and forgetting changes no frame: 60 s of the seed setup forgetting at every
    chunk give the datagrams of a run that forgets nothing."""
    scenario = Scenario.load(SEED_SCENARIO)
    monkeypatch.setattr(emulator_module, "FORGET_BATCH", 1 << 62)
    kept_all = [(d.host_time_s, d.processor_id, d.frames) for d in Emulator(scenario).datagrams(60)]
    monkeypatch.setattr(emulator_module, "FORGET_BATCH", 1)
    retained: list[int] = []
    run_forgetting = emulator_module._Run(Emulator(scenario), 60.0)
    forgetting = []
    for d in run_forgetting.iterate():
        forgetting.append((d.host_time_s, d.processor_id, d.frames))
        retained.append(max(s.retained for s in run_forgetting.schedules))
    assert forgetting == kept_all
    # 60 s at up to ~30 rev/s is ~1,800 strobes per transmitter; a chunk (0.25 s) needs ~10
    rate = max(t.rev_per_s for t in scenario.transmitters)
    assert max(retained) <= 2 + math.ceil(rate * (emulator_module.CHUNK_S + 0.1)) + 8
