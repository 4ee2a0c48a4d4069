"""Replay: recorded arrivals come back with their recorded host times, paced or not."""

from __future__ import annotations

import asyncio
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from drivers.base import Arrival, create_transport
from drivers.recording import RecordedFrame, RecordingReader, RecordingWriter
from drivers.replay import ReplayTransport
from drivers.virtual import VirtualTransport
from wmps_acq.errors import ConfigError, RecordingError
from wmps_acq.protocol import Heartbeat, Hello, Sweep, encode_frame, encode_message

TIMEOUT_S = 10.0


async def drain(transport: ReplayTransport) -> list[Arrival]:
    out: list[Arrival] = []
    async with asyncio.timeout(TIMEOUT_S):
        async for arrival in transport:
            out.append(arrival)
    return out


def write_session(path: Path) -> list[tuple[float, str, list[bytes]]]:
    """Five arrivals, 0.1 s apart; one holds two frames; one frame is of an unknown type."""
    arrivals = [
        (10.0, "udp:0.0.0.0:5005", [encode_message(Hello(1, 1, 100_000_000, 4), 0)]),
        (
            10.1,
            "udp:0.0.0.0:5005",
            [encode_message(Sweep(1, 0, 2, 1, 5, 6, 7, 8, 3, 9), 1), encode_frame(0x99, b"", 2)],
        ),
        (10.2, "serial:/dev/ttyUSB0", [encode_message(Heartbeat(2, 77, 0, 0), 0)]),
        (10.3, "udp:0.0.0.0:5005", [encode_message(Sweep(1, 0, 2, 2, 5, 6, 7, 8, 3, 9), 4)]),
        (10.4, "serial:/dev/ttyUSB0", [encode_message(Heartbeat(2, 78, 0, 0), 1)]),
    ]
    with RecordingWriter(path, {"config": {"solver": {"method": "auto"}}}) as writer:
        for t, source, frames in arrivals:
            for frame in frames:
                writer.write(t, source, frame)
    return arrivals


async def test_replay_as_fast_as_possible_reproduces_arrivals(tmp_path: Path) -> None:
    path = tmp_path / "s.wmpsrec"
    recorded = write_session(path)
    replay = ReplayTransport(path, speed=0)
    async with replay:
        assert replay.header == {"config": {"solver": {"method": "auto"}}}
        got = await drain(replay)
    assert [(a.host_time_s, a.source, a.frames) for a in got] == recorded
    assert [len(a.messages) for a in got] == [1, 1, 1, 1, 1]  # the 0x99 frame has none
    p1 = replay.accounting.processors[1]
    assert p1.sequence.lost == 1  # seq 3 is missing from processor 1
    assert p1.unknown_types == 1
    assert replay.stats()["truncated"] is False


async def test_replay_paces_at_scaled_speed(tmp_path: Path) -> None:
    """At speed 8 the arrivals recorded 0.1 s apart come 12.5 ms apart: none before its
    scaled time, and the last long before the 0.4 s the recording spans (a replay at 1x,
    which a lower bound alone let pass, takes those 0.4 s; the margin is 0.25 s of
    scheduling delay, the lateness of one sleep: pacing is against the first arrival,
    it does not add up)."""
    path = tmp_path / "s.wmpsrec"
    recorded = write_session(path)
    speed = 8.0
    replay = ReplayTransport(path, speed=speed)
    arrived: list[float] = []
    async with asyncio.timeout(TIMEOUT_S), replay:
        async for _ in replay:
            arrived.append(time.monotonic())
    assert len(arrived) == 5
    scaled = [(t - recorded[0][0]) / speed for t, _, _ in recorded]
    for k, at in enumerate(arrived):
        assert at - arrived[0] >= scaled[k] - 1e-3, k  # (asyncio may wake one clock tick early)
    assert arrived[-1] - arrived[0] < 0.75 * (recorded[-1][0] - recorded[0][0])


async def test_truncated_recording_replays_what_is_whole(tmp_path: Path) -> None:
    path = tmp_path / "s.wmpsrec"
    recorded = write_session(path)
    path.write_bytes(path.read_bytes()[:-5])
    replay = ReplayTransport(path, speed=float("inf"))
    async with replay:
        got = await drain(replay)
    assert [a.frames for a in got] == [r[2] for r in recorded[:-1]]
    assert replay.truncated


async def test_damage_inside_the_file_is_skipped_and_said(tmp_path: Path) -> None:
    path = tmp_path / "s.wmpsrec"
    recorded = write_session(path)
    raw = path.read_bytes()
    third = raw.index(recorded[2][2][0]) - 13  # the record of the third arrival
    path.write_bytes(raw[:third] + bytes(13) + raw[third + 13 :])  # its record header zeroed
    replay = ReplayTransport(path, speed=0)
    async with replay:
        got = await drain(replay)
    assert [a.frames for a in got] == [r[2] for r in recorded if r is not recorded[2]]
    assert replay.error is not None
    assert f"at byte {third}" in replay.stats()["error"]
    assert not replay.truncated


async def test_a_read_error_after_damage_is_what_the_replay_says(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Damage skipped, then the file cannot be read on: the replay ends there and says
    that (the damage summary, taken again after every block, overwrote it)."""
    path = tmp_path / "s.wmpsrec"
    recorded = write_session(path)
    raw = path.read_bytes()
    third = raw.index(recorded[2][2][0]) - 13
    path.write_bytes(raw[:third] + bytes(13) + raw[third + 13 :])
    records = RecordingReader._records

    def failing(reader: RecordingReader, file: Any) -> Iterator[RecordedFrame]:
        for k, record in enumerate(records(reader, file)):
            if k == 3:
                raise RecordingError("cannot read: Input/output error")
            yield record

    monkeypatch.setattr(RecordingReader, "_records", failing)
    monkeypatch.setattr("drivers.replay.READ_BLOCK", 2)  # the error inside a block, one after
    replay = ReplayTransport(path, speed=0)
    async with replay:
        got = await drain(replay)
    assert 0 < len(got) < len(recorded) - 1  # what was read before the error
    assert replay.error == "cannot read: Input/output error; the replay ends there"


async def test_bad_file_and_bad_speed(tmp_path: Path) -> None:
    path = tmp_path / "x.wmpsrec"
    path.write_bytes(b"not a recording")
    with pytest.raises(RecordingError):
        await ReplayTransport(path).open()
    with pytest.raises(ConfigError):
        ReplayTransport(path, speed=-1)
    with pytest.raises(ConfigError):
        ReplayTransport(path, speed=float("nan"))


async def test_record_then_replay_round_trip_from_a_live_input(tmp_path: Path) -> None:
    """What a live transport delivered, recorded as the service does, replays identically."""
    live = VirtualTransport("record-test")
    path = tmp_path / "live.wmpsrec"
    seen: list[Arrival] = []
    async with live:
        for seq in range(20):
            frame = encode_message(Sweep(4, seq % 3, 1, seq, seq * 10, 1, 2, 3, 3, 0), seq)
            live.inject(frame + (frame if seq == 7 else b""), peer="10.0.0.4:4000")
        with RecordingWriter(path, {}) as writer:
            async with asyncio.timeout(TIMEOUT_S):
                while sum(len(a.frames) for a in seen) < 21:
                    arrival = await live.recv()
                    assert arrival is not None
                    seen.append(arrival)
                    for frame in arrival.frames:
                        writer.write(arrival.host_time_s, arrival.source, frame)
    replay = create_transport("replay", path=str(path), speed=0)
    async with replay:
        got = await drain(replay)  # type: ignore[arg-type]
    assert [(a.host_time_s, a.frames, a.messages) for a in got] == [
        (a.host_time_s, a.frames, a.messages) for a in seen
    ]
    assert replay.accounting.processors[4].sequence.duplicates == 1
