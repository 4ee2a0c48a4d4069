"""End to end: emulator -> UDP or serial -> the service -> a real mosquitto -> a subscriber.

The emulator plays the seed paper's experiment at its first robot location:
for 1 s the target is seen by both transmitters, then a board hides each
receiver from one transmitter (the paper's occlusion). Every published pose is
compared with the emulator's ground truth.
"""

from __future__ import annotations

import asyncio
from typing import Any

import numpy as np
import pytest

from simulator.emulator import Datagram, Emulator
from simulator.outputs import PtyPort, Sink, UdpSink
from simulator.scenario import Scenario
from tests.broker import MosquittoBroker, Subscriber
from tests.service_harness import (
    SCENARIOS,
    free_udp_port,
    offline_poses,
    play,
    pose_errors,
    poses_until,
    running,
    service_config,
)
from wmps_acq.config import ServiceConfig
from wmps_acq.demo.run import demo_config
from wmps_acq.protocol.stats import InputStats
from wmps_acq.service.runner import Service

#: Simulated seconds played: 1 s unoccluded, then 0.6 s behind the board.
PLAYED_S = 1.6
BOARD_FROM_S = 1.0
#: A pose is right when its error is within this many of its own stated 1-sigma
#: (or within a floor for axes the stated sigma makes tiny).
SIGMAS = 5.0


def _scenario() -> Scenario:
    return Scenario.load(SCENARIOS / "liu2013.toml")


def _check_against_truth(
    poses: list[dict[str, Any]],
    emulator: Emulator,
    expect_method: dict[bool, str],
    min_poses: int = 40,
) -> None:
    truth = emulator.truth
    assert len(poses) >= min_poses, f"only {len(poses)} poses"
    seqs = [p["seq"] for p in poses]
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs))), "gaps or duplicates in seq"
    in_range: list[bool] = []
    for pose in poses:
        t_true = truth.clock(1).true_time(pose["t"])
        R_true, T_true = truth.pose_at("target", t_true)
        dpos, drot = pose_errors(pose, R_true, T_true)
        sigma_pos = float(np.linalg.norm(pose["std_position_mm"]))
        sigma_rot = float(np.linalg.norm(pose["std_rotation_deg"]))
        assert dpos <= SIGMAS * sigma_pos + 1e-3, (pose["method"], dpos, sigma_pos)
        assert drot <= SIGMAS * sigma_rot + 1e-5, (pose["method"], drot, sigma_rot)
        behind_board = t_true >= BOARD_FROM_S + 0.05
        if t_true < BOARD_FROM_S - 0.05 or behind_board:
            assert pose["method"] == expect_method[behind_board]
            # behind the board each receiver is seen mostly by one transmitter (some
            # single fans); in the clear the faster transmitter (35 rev/s) puts one or
            # two revolutions in a cycle. The tracker's gate may set a crossing aside,
            # and a cycle closed at its deadline on a loaded machine has fewer.
            lo, hi = (12, 23) if behind_board else (22, 36)
            every_receiver = sorted(pose["receivers"]) == [f"1:{c}" for c in range(1, 7)]
            in_range.append(lo <= pose["n_planes"] <= hi and every_receiver)
            assert 6 <= pose["n_planes"] <= hi
    assert sum(in_range) >= 0.9 * len(in_range), "too many cycles with missing planes"


async def _play_over_udp(
    broker: MosquittoBroker, method: str, workers: int | None = None
) -> tuple[list[dict[str, Any]], Emulator]:
    scenario = _scenario()
    emulator = Emulator(scenario)
    port = free_udp_port()
    config = service_config(
        scenario, broker, [{"kind": "udp", "bind": f"127.0.0.1:{port}"}], method=method,
        workers=workers,
    )
    async with (
        Subscriber(broker, ["wmps/objects/+/pose"], client_id=f"e2e-{method}-{workers}") as sub,
        running(Service(config)),
    ):
        sink = await UdpSink("127.0.0.1", port).open([p.id for p in scenario.processors])
        try:
            await play(emulator, [sink], seconds=PLAYED_S)
        finally:
            sink.close()
        t_end = emulator.truth.clock(1).seconds(PLAYED_S - 0.1)
        poses = await poses_until(sub, t_end)
    return poses, emulator


@pytest.mark.parametrize("workers", [None, 0], ids=["process", "thread"])
async def test_auto_uses_every_plane_and_matches_truth_over_udp(
    mosquitto: MosquittoBroker, workers: int | None
) -> None:
    poses, emulator = await _play_over_udp(mosquitto, "auto", workers)
    _check_against_truth(poses, emulator, {False: "all_planes", True: "all_planes"})


async def test_forced_paper_method_is_named_and_matches_truth(mosquitto: MosquittoBroker) -> None:
    # six_point needs every receiver seen by one transmitter: it applies throughout
    # (two transmitters is more than enough); the pose must say which method made it.
    poses, emulator = await _play_over_udp(mosquitto, "six_point")
    behind = [p for p in poses if emulator.truth.clock(1).true_time(p["t"]) > BOARD_FROM_S + 0.05]
    assert behind, "no pose from behind the board"
    _check_against_truth(behind, emulator, {False: "six_point", True: "six_point"}, min_poses=12)


async def test_serial_pty_input_gives_the_same_quality(mosquitto: MosquittoBroker) -> None:
    scenario = _scenario()
    emulator = Emulator(scenario)
    pty = PtyPort()
    try:
        config = service_config(
            scenario, mosquitto, [{"kind": "serial", "port": pty.slave_name, "baudrate": 921600}]
        )
        async with (
            Subscriber(mosquitto, ["wmps/objects/+/pose"], client_id="e2e-serial") as sub,
            running(Service(config)),
        ):
            sink = pty.sink()
            try:
                await play(emulator, [sink], seconds=PLAYED_S)
            finally:
                await asyncio.to_thread(sink.close)
            poses = await poses_until(sub, emulator.truth.clock(1).seconds(PLAYED_S - 0.1))
    finally:
        pty.close()
    _check_against_truth(poses, emulator, {False: "all_planes", True: "all_planes"})


@pytest.mark.parametrize("junk_every", [3])
async def test_junk_between_good_datagrams_changes_nothing(
    mosquitto: MosquittoBroker, junk_every: int
) -> None:
    """Junk datagrams and corrupt frames between good ones: the same good poses."""
    scenario = _scenario()
    emulator = Emulator(scenario)
    port = free_udp_port()
    config = service_config(scenario, mosquitto, [{"kind": "udp", "bind": f"127.0.0.1:{port}"}])
    rng = np.random.default_rng(7)
    async with (
        Subscriber(mosquitto, ["wmps/objects/+/pose"], client_id="e2e-junk") as sub,
        running(Service(config)) as service,
    ):
        sink = await UdpSink("127.0.0.1", port).open([p.id for p in scenario.processors])
        junk = _JunkSink(sink, rng, junk_every)
        try:
            await play(emulator, [junk], seconds=PLAYED_S)
        finally:
            sink.close()
        poses = await poses_until(sub, emulator.truth.clock(1).seconds(PLAYED_S - 0.1))
        crc_errors = sum(s.crc_errors for s in service.transports[0].inputs.values())
        health = service.health()
    _check_against_truth(poses, emulator, {False: "all_planes", True: "all_planes"})
    assert crc_errors >= junk.corrupted > 0
    assert health.crc_errors == crc_errors


class _Collected:
    """A sink that keeps what it is sent."""

    def __init__(self) -> None:
        self.datagrams: list[Datagram] = []

    def send(self, datagram: Datagram) -> None:
        self.datagrams.append(datagram)

    def close(self) -> None:
        return None


def _pose_bytes(config: ServiceConfig, datagrams: list[Datagram]) -> tuple[list[bytes], InputStats]:
    """Every pose payload the service's decoding and pipeline make of ``datagrams``."""
    poses, stats = offline_poses(config, datagrams)
    return [p.to_json() for p in poses], stats


def test_junk_and_corrupt_datagrams_leave_every_pose_byte_identical() -> None:
    """The issue's "change nothing in the poses", to the byte: the same emulator run through
    the service's datagram decoding and pipeline, without and with the junk (no network
    timing here, so the two runs close the same cycles)."""
    scenario = _scenario()
    config = demo_config(scenario, ("127.0.0.1", 1883), 5005)
    clean = list(Emulator(scenario).datagrams(PLAYED_S))
    collected = _Collected()
    junk = _JunkSink(collected, np.random.default_rng(7), 3)
    for datagram in clean:
        junk.send(datagram)
    assert len(collected.datagrams) == len(clean) + 2 * junk.corrupted
    expected, clean_stats = _pose_bytes(config, clean)
    got, junk_stats = _pose_bytes(config, collected.datagrams)
    assert len(expected) >= 40
    assert got == expected
    assert clean_stats.crc_errors == 0
    assert junk_stats.crc_errors >= junk.corrupted > 0


class _JunkSink:
    """Forwards good datagrams, and after every ``every``-th one sends junk and a corrupt copy."""

    def __init__(self, sink: Sink, rng: np.random.Generator, every: int) -> None:
        self.sink = sink
        self.rng = rng
        self.every = every
        self.count = 0
        self.corrupted = 0

    def send(self, datagram: Datagram) -> None:
        self.sink.send(datagram)
        self.count += 1
        if self.count % self.every:
            return
        noise = self.rng.integers(0, 256, size=int(self.rng.integers(1, 200)), dtype=np.uint8)
        self.sink.send(Datagram(datagram.host_time_s, datagram.processor_id, [noise.tobytes()]))
        frame = bytearray(datagram.frames[0])
        frame[10] ^= 0x40  # a flipped payload bit: the CRC must reject it
        self.sink.send(Datagram(datagram.host_time_s, datagram.processor_id, [bytes(frame)]))
        self.corrupted += 1

    def close(self) -> None:
        self.sink.close()
