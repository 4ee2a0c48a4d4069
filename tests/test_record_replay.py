"""Record and replay (issue 6): replay gives the poses the live service published.

Setup of the acceptance test: the emulator plays the seed paper's experiment
over UDP into the live service (real mosquitto, real subscriber); the
service's UDP input is wrapped in a `RecordingTap`, so the recording holds
exactly the arrivals, with exactly the host receive times, that the live
pipeline ingested. (Two sockets, one for the service and one for a separate
recorder, would give each datagram two slightly different receive times and
possibly a different grouping into arrivals; a cycle closed at its deadline
could then differ legitimately. The tap removes that difference, so the test
can demand identity.) The recording is then replayed twice, as fast as
possible into JSON lines and paced at 4x real time onto the broker, and every
live pose must come back field for field, except ``run_id`` and ``seq`` up to a
constant offset.
"""

from __future__ import annotations

import asyncio
import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from drivers.recording import RecordingReader
from simulator.emulator import Emulator
from simulator.outputs import UdpSink
from simulator.scenario import Scenario
from tests.broker import MosquittoBroker, Subscriber
from tests.service_harness import (
    SCENARIOS,
    free_udp_port,
    play,
    pose_errors,
    poses_until,
    running,
    service_config,
)
from wmps_acq.config import ServiceConfig
from wmps_acq.errors import RecordingError
from wmps_acq.payloads import PosePayload, new_run_id
from wmps_acq.publish import MqttPublisher
from wmps_acq.publish.mqtt import package_version
from wmps_acq.service.inputs import transport_for
from wmps_acq.service.offline import JsonlSink, MqttSink, Replay
from wmps_acq.service.recorder import (
    FLUSH_INTERVAL_S,
    ArrivalRecorder,
    Recorder,
    RecordingTap,
    recording_header,
)
from wmps_acq.service.runner import Service

#: Simulated seconds played: 1 s unoccluded, then 0.6 s behind the board.
PLAYED_S = 1.6

#: Fields that legitimately differ between two runs of the same data (a replay has no
#: wall time: its host times are the recording's, docs/record-replay.md).
RUN_FIELDS = ("run_id", "seq", "t_unix")


def _udp_setup(broker: MosquittoBroker) -> tuple[Scenario, Emulator, int, ServiceConfig]:
    """The seed paper's scenario, its emulator, a free UDP port and the matching config."""
    scenario = Scenario.load(SCENARIOS / "liu2013.toml")
    port = free_udp_port()
    config = service_config(scenario, broker, [{"kind": "udp", "bind": f"127.0.0.1:{port}"}])
    return scenario, Emulator(scenario), port, config


def _comparable(pose: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in pose.items() if k not in RUN_FIELDS}


def assert_same_poses(live: list[dict[str, Any]], replayed: list[dict[str, Any]]) -> None:
    """Every live pose is replayed, in order, identical but for run_id and a seq offset.

    The replay may hold a few more at the end: the cycles the live service still
    had open when it was stopped (replay flushes them at the end of the file).
    """
    assert len(live) >= 40, f"only {len(live)} live poses"
    assert len(replayed) >= len(live)
    assert len(replayed) - len(live) <= 5, "replay produced far more poses than live"
    offset = replayed[0]["seq"] - live[0]["seq"]
    assert not any("t_unix" in p for p in replayed)
    for i, (a, b) in enumerate(zip(live, replayed, strict=False)):
        assert _comparable(a) == _comparable(b), f"pose {i} differs"
        assert b["seq"] - a["seq"] == offset, f"pose {i}: seq offset changed"
    assert len({p["run_id"] for p in replayed}) == 1
    assert replayed[0]["run_id"] != live[0]["run_id"]


async def _replay_to_broker(
    broker: MosquittoBroker, config: ServiceConfig, path: Path, speed: float
) -> list[dict[str, Any]]:
    run_id = new_run_id()
    async with Subscriber(
        broker, ["wmps/objects/+/pose", "wmps/status", "wmps/health"], client_id="replay-sub"
    ) as sub:
        sink = MqttSink(MqttPublisher(config.mqtt, run_id))
        replay = Replay(config, path, sink, speed=speed, run_id=run_id)
        sink.health = replay.health
        async with sink.running():
            summary = await replay.run()
        poses: list[dict[str, Any]] = []
        states: list[str] = []
        health: list[dict[str, Any]] = []
        async with asyncio.timeout(10):
            while len(poses) < summary.poses or "offline" not in states or not health:
                message = await sub.messages.get()
                assert isinstance(message.payload, bytes)
                payload = json.loads(message.payload)
                if payload.get("run_id") != run_id:
                    continue  # the live run's retained status
                if "/pose" in str(message.topic):
                    poses.append(payload)
                elif "/health" in str(message.topic):
                    health.append(payload)
                else:
                    states.append(payload["state"])
    assert states[0] == "online"
    assert states[-1] == "offline"
    # the final health report counts what the replay read and published
    assert health[-1]["frames"] == summary.frames
    assert health[-1]["poses_per_object"] == {"target": summary.poses}
    return poses


async def test_replay_gives_the_live_poses_at_any_speed(
    mosquitto: MosquittoBroker, tmp_path: Path
) -> None:
    scenario, emulator, port, config = _udp_setup(mosquitto)
    path = tmp_path / "live.wmpsrec"
    udp = transport_for(config.inputs[0])
    header = recording_header(config, [udp.name], command="test")
    async with (
        ArrivalRecorder(path, header) as recorder,
        Subscriber(mosquitto, ["wmps/objects/+/pose"], client_id="live-sub") as sub,
        running(Service(config, transports=[RecordingTap(udp, recorder)])),
    ):
        sink = await UdpSink("127.0.0.1", port).open([p.id for p in scenario.processors])
        try:
            await play(emulator, [sink], seconds=PLAYED_S)
        finally:
            sink.close()
        live = await poses_until(sub, emulator.truth.clock(1).seconds(PLAYED_S - 0.1))
    assert recorder.dropped_frames == 0
    assert recorder.written_frames == recorder.frames > 500

    jsonl = tmp_path / "replay.jsonl"
    with jsonl.open("wb") as file:
        fast = await Replay(config, path, JsonlSink(file), speed=0.0).run()
    lines = [json.loads(line) for line in jsonl.read_text().splitlines()]
    assert fast.poses == len(lines)
    assert fast.damage is None
    assert not fast.truncated
    for line in lines:
        PosePayload.model_validate(line)  # each line is a pose payload as published
    assert_same_poses(live, lines)

    paced = await _replay_to_broker(mosquitto, config, path, speed=4.0)
    assert_same_poses(live, paced)
    assert [_comparable(p) for p in paced] == [_comparable(p) for p in lines]


async def test_record_stores_every_frame_sent_with_the_configuration(
    mosquitto: MosquittoBroker, tmp_path: Path
) -> None:
    """The record path: every frame the emulator sent, in order, behind the header."""
    scenario, emulator, port, config = _udp_setup(mosquitto)
    path = tmp_path / "rec.wmpsrec"
    recorder = Recorder(config, path)
    stop = asyncio.Event()
    task = asyncio.create_task(recorder.run(stop))
    async with asyncio.timeout(10):
        await recorder.ready.wait()
    sink = await UdpSink("127.0.0.1", port).open([p.id for p in scenario.processors])
    try:
        sent = await play(emulator, [sink], seconds=0.5)
    finally:
        sink.close()
    expected = [f for d in emulator.datagrams(0.5) for f in d.frames]
    assert recorder.recorder is not None
    async with asyncio.timeout(10):  # the last datagrams may still be in the socket
        await recorder.recorder.wait_frames(len(expected))
    stop.set()
    summary = await task
    assert sent > 0
    assert summary.frames == len(expected)
    assert summary.dropped_frames == 0

    reader = RecordingReader(path)
    records = list(reader)
    assert [r.frame for r in records] == expected
    assert {r.source for r in records} == {f"udp:127.0.0.1:{port}"}
    times = [r.host_time_s for r in records]
    assert times == sorted(times)
    assert reader.header["config"] == config.model_dump(mode="json")
    assert reader.header["software"] == {"name": "wmps-acq", "version": package_version()}
    assert reader.header["inputs"] == [f"udp:127.0.0.1:{port}"]

    # and the recording replays into poses that match the ground truth
    jsonl = tmp_path / "out.jsonl"
    with jsonl.open("wb") as file:
        replayed = await Replay(config, path, JsonlSink(file)).run()
    assert replayed.poses >= 10
    for line in jsonl.read_text().splitlines():
        pose = json.loads(line)
        R_true, T_true = emulator.truth.pose_at("target", emulator.truth.clock(1).true_time(
            pose["t"]))
        dpos, drot = pose_errors(pose, R_true, T_true)
        # within 5 of the pose's own stated 1-sigma (as the end-to-end tests demand)
        assert dpos <= 5.0 * float(np.linalg.norm(pose["std_position_mm"])) + 1e-3, pose
        assert drot <= 5.0 * float(np.linalg.norm(pose["std_rotation_deg"])) + 1e-5, pose


@pytest.mark.parametrize("max_pending", [3])
async def test_a_stalled_disk_drops_and_counts_instead_of_growing(
    tmp_path: Path, max_pending: int
) -> None:
    from drivers.base import Arrival

    async with ArrivalRecorder(tmp_path / "r.wmpsrec", {}, max_pending_frames=max_pending) as rec:
        for k in range(5):  # no await in between: the writer thread cannot take any
            rec.add(Arrival(float(k), "udp:x", [b"\x01\x02"], []))
    assert (rec.frames, rec.dropped_frames, rec.written_frames) == (3, 2, 3)
    assert [r.host_time_s for r in RecordingReader(tmp_path / "r.wmpsrec")] == [0.0, 1.0, 2.0]


async def test_a_full_disk_ends_the_recording_with_an_error() -> None:
    from drivers.base import Arrival

    frame = bytes(1000)
    rec = ArrivalRecorder("/dev/full", {})  # every write: ENOSPC

    async def fill_until_failed() -> None:
        async with rec:
            for k in range(64):  # more than the file buffer holds
                rec.add(Arrival(float(k), "udp:x", [frame], []))
            async with asyncio.timeout(10):
                await rec.failed.wait()
            rec.add(Arrival(99.0, "udp:x", [frame], []))  # ignored once failed

    with pytest.raises(RecordingError, match="cannot write to recording"):
        await fill_until_failed()
    assert rec.frames == 64


def _frames_on_disk(path: Path) -> int:
    """Frames a crash of the recorder now would leave in the file (what the OS holds)."""
    try:
        return len(list(RecordingReader(path)))
    except RecordingError:  # not even the header is there yet
        return 0


async def test_the_last_frames_reach_the_os_in_time_even_when_no_more_arrive(
    tmp_path: Path,
) -> None:
    """The recorder flushes at least every FLUSH_INTERVAL_S: an input falling silent must not
    leave its last frames in the process's buffer (a crash or power loss would lose them)."""
    from drivers.base import Arrival

    path = tmp_path / "r.wmpsrec"
    async with ArrivalRecorder(path, {}) as rec:
        for k in range(3):
            rec.add(Arrival(float(k), "udp:x", [b"\x01\x02"], []))
        for _ in range(int((FLUSH_INTERVAL_S + 3.0) / 0.02)):
            if _frames_on_disk(path) == 3:
                break
            await asyncio.sleep(0.02)  # poll interval: a file's content cannot be awaited
        assert _frames_on_disk(path) == 3


async def test_a_full_disk_under_run_record_keeps_serving_and_says_so_in_health() -> None:
    """`run --record` on a disk that fills up: the tapped input goes on delivering, and its
    stats (the health topic's inputs) say that the recording failed and what it missed."""
    from drivers.virtual import VirtualTransport
    from wmps_acq.protocol import Sweep, encode_message

    frames = [encode_message(Sweep(1, 1, 2, k, 10 * k, 5, 6, 7, 3, 9), k) for k in range(400)]
    rec = ArrivalRecorder("/dev/full", {})  # every write: ENOSPC
    tap = RecordingTap(VirtualTransport("full-disk-tap"), rec)

    async def receive(n: int) -> None:
        got = 0
        while got < n:
            arrival = await tap.recv()
            assert arrival is not None
            got += len(arrival.frames)

    async def serve_while_the_disk_is_full() -> None:
        async with rec, tap:
            for frame in frames[:300]:  # more than the file buffer holds
                tap.inner.inject(frame)  # type: ignore[attr-defined]
            async with asyncio.timeout(10):
                await receive(300)
                await rec.failed.wait()
                for frame in frames[300:]:
                    tap.inner.inject(frame)  # type: ignore[attr-defined]
                await receive(100)  # still serving
            seen.update(tap.stats()["recording"])

    seen: dict[str, Any] = {}
    with pytest.raises(RecordingError, match="cannot write to recording"):  # at the end
        await serve_while_the_disk_is_full()
    assert "No space left" in seen["error"]
    assert (seen["frames"], seen["unrecorded_frames"]) == (300, 100)
    assert seen["written_frames"] < 300
