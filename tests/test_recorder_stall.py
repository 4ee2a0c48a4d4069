"""The recorder against a stalled disk, its memory bound, and when it creates the file.

A stalled disk is a FIFO: with a reader that never reads (it is "mounted" but takes
nothing once the pipe is full), or with no reader at all (opening it for writing
blocks, like a hung network mount). Each test bounds what must return in time with
`asyncio.timeout`; at its end the FIFO's reader goes away, so that a writer thread
left blocked in a write fails (EPIPE) and ends.
"""

from __future__ import annotations

import asyncio
import contextlib
import gc
import json
import os
import signal
import socket
import sys
import time
import tracemalloc
import weakref
from collections.abc import Coroutine, Iterator
from pathlib import Path
from typing import Any

import pytest

from drivers.base import Arrival
from drivers.recording import RecordingReader
from drivers.udp import UdpTransport
from drivers.virtual import VirtualTransport
from simulator.emulator import Emulator
from simulator.outputs import UdpSink
from simulator.runner import send
from simulator.scenario import Scenario
from simulator.service_config import service_config_toml
from tests.broker import MosquittoBroker, Subscriber
from tests.service_harness import SCENARIOS, free_udp_port, wait_udp_bound
from wmps_acq.cli import main
from wmps_acq.errors import RecordingError, TransportError
from wmps_acq.protocol import Sweep, encode_message
from wmps_acq.service.recorder import CLOSE_TIMEOUT_S, ArrivalRecorder, RecordingTap

ROOT = Path(__file__).resolve().parent.parent
DEPLOY_CONFIG = ROOT / "deploy" / "liu2013.toml"
WAIT_S = 20.0
#: What a shutdown on a stalled disk may take at most (systemd's TimeoutStopSec is 10 s).
STOP_BOUND_S = 8.0


@contextlib.contextmanager
def _stalled_fifo(path: Path) -> Iterator[int]:
    """A FIFO at ``path`` with a reader that never reads (its fd is yielded): writes go
    through until the pipe is full, then block. Closing the reader ends them (EPIPE)."""
    os.mkfifo(path)
    reader = os.open(path, os.O_RDONLY | os.O_NONBLOCK)
    try:
        yield reader
    finally:
        os.close(reader)


def _env(**overrides: str) -> dict[str, str]:
    return {**os.environ, "PYTHONPATH": str(ROOT), **overrides}


def _record_config(path: Path, port: int) -> Path:
    scenario = Scenario.load(SCENARIOS / "liu2013.toml")
    path.write_text(service_config_toml(scenario, [{"kind": "udp", "bind": f"127.0.0.1:{port}"}]))
    return path


async def _within(bound_s: float, close: Coroutine[Any, Any, None]) -> float:
    """Run ``close`` to its end within ``bound_s``, else fail; how long it took. (It runs
    shielded: a close stuck in its cleanup would otherwise hang the test itself.)"""
    task = asyncio.create_task(close)
    started = time.monotonic()
    try:
        async with asyncio.timeout(bound_s):
            await asyncio.shield(task)
    except TimeoutError:
        pytest.fail(f"the close still runs {bound_s} s on (a stalled disk hangs it)")
    return time.monotonic() - started


async def _stopped(proc: asyncio.subprocess.Process) -> tuple[int, float, str]:
    """SIGTERM ``proc``: its exit status, how long it took, its stderr."""
    started = time.monotonic()
    proc.send_signal(signal.SIGTERM)
    assert proc.stderr is not None
    async with asyncio.timeout(STOP_BOUND_S):
        err, rc = await asyncio.gather(proc.stderr.read(), proc.wait())
    return rc, time.monotonic() - started, err.decode()


# ------------------------------------------------------------------ a stalled disk
async def test_a_close_on_a_stalled_disk_returns_in_time_and_counts_what_is_left(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    """The writer thread blocks in a write for ever: the close gives up on it after
    `CLOSE_TIMEOUT_S`, counts the frames not in the OS's hands as unrecorded and says so
    once; it is no write error (the doc: a stalled disk drops and counts)."""
    path = tmp_path / "stalled.wmpsrec"
    frames = [bytes(200)] * 4
    with _stalled_fifo(path):
        rec = ArrivalRecorder(path, {})
        await rec.__aenter__()
        for k in range(1000):  # 850 kB: far more than the pipe and the file buffer take
            rec.add(Arrival(float(k), "udp:x", frames, []))
        elapsed = await _within(STOP_BOUND_S, rec.__aexit__(None, None, None))
    assert elapsed < CLOSE_TIMEOUT_S + 2.0
    assert rec.error is None
    assert rec.frames == 4000
    assert rec.unrecorded_frames > 0
    assert rec.written_frames + rec.unrecorded_frames == rec.frames
    said = [r for r in caplog.records if "not recorded" in r.getMessage()]
    assert len(said) == 1, said
    assert f"{rec.unrecorded_frames} frames are not recorded" in said[0].getMessage()


async def test_record_onto_a_disk_that_hangs_exits_0_in_time_on_sigterm(tmp_path: Path) -> None:
    """`wmps-acq record` onto a file whose creation hangs (a FIFO nobody reads: opening it
    blocks): SIGTERM still ends it with status 0 well within TimeoutStopSec."""
    port = free_udp_port()
    config = _record_config(tmp_path / "c.toml", port)
    fifo = tmp_path / "hung.wmpsrec"
    os.mkfifo(fifo)
    proc = await asyncio.create_subprocess_exec(
        sys.executable, "-m", "wmps_acq.cli", "record", "--config", str(config),
        "-o", str(fifo), stderr=asyncio.subprocess.PIPE, env=_env(),
    )  # fmt: skip
    try:
        async with asyncio.timeout(WAIT_S):
            await wait_udp_bound(port)  # the input is open: the file is being created
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
            for k in range(10):
                sock.sendto(encode_message(Sweep(1, 1, 2, k, 10 * k, 5, 6, 7, 3, 9), k),
                            ("127.0.0.1", port))
        rc, elapsed, err = await _stopped(proc)
    finally:
        if proc.returncode is None:
            proc.kill()
            await proc.wait()
    assert rc == 0, err
    assert elapsed < STOP_BOUND_S
    assert "did not take the end of the recording" in err
    assert "Traceback" not in err


async def test_run_record_on_a_stalled_disk_serves_and_exits_0_in_time_on_sigterm(
    mosquitto: MosquittoBroker, tmp_path: Path
) -> None:
    """`run --record` onto a disk that stops taking data: poses go on being published,
    health shows the recording falling behind, and SIGTERM ends the service with status 0
    within TimeoutStopSec, the frames left unwritten counted and said."""
    scenario = Scenario.load(SCENARIOS / "liu2013.toml")
    datagrams = list(Emulator(scenario).datagrams(10.0))  # ~200 kB of records
    processors = [p.id for p in scenario.processors]
    port = free_udp_port()
    env = _env(
        WMPS_MQTT__PORT=str(mosquitto.port),
        WMPS_MQTT__TOPIC_PREFIX="stall",
        WMPS_MQTT__HEALTH_INTERVAL_S="0.5",
        WMPS_INPUTS=json.dumps([{"kind": "udp", "bind": f"127.0.0.1:{port}"}]),
    )
    fifo = tmp_path / "stalled.wmpsrec"
    with _stalled_fifo(fifo):
        async with Subscriber(
            mosquitto, ["stall/objects/+/pose", "stall/health"], client_id="stall-sub"
        ) as sub:
            proc = await asyncio.create_subprocess_exec(
                sys.executable, "-m", "wmps_acq.cli", "run", "--config", str(DEPLOY_CONFIG),
                "--record", str(fifo), stderr=asyncio.subprocess.PIPE, env=env,
            )  # fmt: skip
            try:
                async with asyncio.timeout(WAIT_S):
                    await wait_udp_bound(port)
                    sink = await UdpSink("127.0.0.1", port).open(processors)
                    try:
                        await send(datagrams, [sink], speed=5.0)
                    finally:
                        sink.close()
                    poses, last_written = 0, -1
                    while True:
                        message = await sub.messages.get()
                        assert isinstance(message.payload, bytes)
                        if "/pose" in str(message.topic):
                            poses += 1
                            continue
                        recording: dict[str, Any] = next(
                            iter(json.loads(message.payload)["inputs"].values())
                        )["recording"]
                        # more than the file buffer (8 KiB) pending, and not one frame
                        # written between two reports: the writer thread is blocked on
                        # the full pipe, and the stop must write those
                        written = recording["written_frames"]
                        behind = recording["frames"] - written
                        if written == last_written and behind >= 200 and poses:
                            break
                        last_written = written
                rc, elapsed, err = await _stopped(proc)
            finally:
                if proc.returncode is None:
                    proc.kill()
                    await proc.wait()
    assert rc == 0, err
    assert elapsed < STOP_BOUND_S
    assert recording["error"] is None
    assert "frames are not recorded" in err
    assert "Traceback" not in err


# ------------------------------------------------------------------ the memory bound
async def test_frames_in_the_writer_threads_hands_count_toward_the_bound(tmp_path: Path) -> None:
    """The bound is on frames accepted and not yet written, the batch the stalled writer
    thread holds included (they were not counted: 1,125,889 frames held at a bound of 2^20)."""
    bound = 256
    frame = bytes(1000)  # 256 of them: far more than the pipe and the file buffer take
    path = tmp_path / "stalled.wmpsrec"
    held = 0
    with _stalled_fifo(path):
        rec = ArrivalRecorder(path, {}, max_pending_frames=bound)
        await rec.__aenter__()
        try:
            k = 0
            while rec.dropped_frames == 0:
                rec.add(Arrival(float(k), "udp:x", [frame], []))
                k += 1
                held = max(held, rec.frames - rec.written_frames)
                await asyncio.sleep(0)  # one loop pass, as between two arrivals
            assert held <= bound
        finally:
            await _within(STOP_BOUND_S, rec.__aexit__(None, None, None))
    assert rec.written_frames + rec.unrecorded_frames == rec.frames


class _Message:
    """Stands for a decoded message (which the file does not get)."""


async def test_the_pending_frames_keep_no_arrival_nor_its_messages(tmp_path: Path) -> None:
    rec = ArrivalRecorder(tmp_path / "r.wmpsrec", {})  # not entered: nothing is written
    message = _Message()
    alive = weakref.ref(message)
    rec.add(Arrival(0.0, "udp:x", [bytes(40)], [message]))  # type: ignore[list-item]
    del message
    gc.collect()
    assert alive() is None, "the recorder keeps the arrival's messages"
    assert rec.frames == 1


@pytest.mark.parametrize(("per_arrival", "most"), [(16, 1.15), (1, 1.6)])
async def test_the_pending_frames_take_little_more_than_their_bytes(
    tmp_path: Path, per_arrival: int, most: float
) -> None:
    """At the bound, on a disk stalled from the start, the recorder holds little more than
    the frames' own bytes (docs/record-replay.md: about 45 MB for 2^20 sweep frames of 40
    bytes, 16 a datagram; 60 MB one a datagram). It held whole arrivals with their decoded
    messages: 3.8 times the frames' bytes for 16 a datagram, 9.6 for one."""
    bound = 1 << 14
    rec = ArrivalRecorder(tmp_path / "r.wmpsrec", {}, max_pending_frames=bound)  # not
    # entered: no writer thread takes anything
    tracemalloc.start()
    try:
        before = tracemalloc.get_traced_memory()[0]
        k = 0
        while rec.dropped_frames == 0:
            # fresh frames, as a socket delivers them, and fresh messages
            frames = [bytes([k % 251, j]) * 20 for j in range(per_arrival)]
            sweeps = [Sweep(1, 1, 2, j, 10 * j, 5, 6, 7, 3, 9) for j in range(per_arrival)]
            rec.add(Arrival(float(k), "udp:x", frames, list(sweeps)))
            k += 1
        del frames, sweeps
        held = tracemalloc.get_traced_memory()[0] - before
    finally:
        tracemalloc.stop()
    assert rec.frames == bound
    assert rec.bytes == 40 * bound
    assert held <= most * rec.bytes, f"{held / rec.bytes:.2f} bytes held per frame byte"


# ------------------------------------------------------------------ creating the file
def test_run_record_with_an_input_in_use_leaves_an_existing_recording_alone(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    """The start fails (UDP port taken, exit 1): yesterday's recording under the same name is
    not truncated (with Restart=on-failure each failed restart emptied it)."""
    previous = tmp_path / "run.wmpsrec"
    previous.write_bytes(b"yesterday's recording" * 1000)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as taken:
        taken.bind(("127.0.0.1", 0))
        bind = f"127.0.0.1:{taken.getsockname()[1]}"
        monkeypatch.setenv("WMPS_INPUTS", json.dumps([{"kind": "udp", "bind": bind}]))
        monkeypatch.setenv("WMPS_SOLVER__WORKERS", "0")
        rc = main(["run", "--config", str(DEPLOY_CONFIG), "--record", str(previous)])
    assert rc == 1
    assert "cannot listen" in capsys.readouterr().err
    assert previous.read_bytes() == b"yesterday's recording" * 1000


async def test_a_failed_start_leaves_the_file_alone_and_a_clean_one_creates_it(
    tmp_path: Path,
) -> None:
    previous = tmp_path / "run.wmpsrec"
    previous.write_bytes(b"keep")
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as taken:
        taken.bind(("127.0.0.1", 0))
        rec = ArrivalRecorder(previous, {"run": 1})
        tap = RecordingTap(UdpTransport(bind=f"127.0.0.1:{taken.getsockname()[1]}"), rec)

        async def start() -> None:  # as `run --record` does
            async with rec, tap:
                pytest.fail("the port is taken")

        with pytest.raises(TransportError):
            await start()
    assert previous.read_bytes() == b"keep"
    assert not rec.opened.is_set()
    async with ArrivalRecorder(previous, {"run": 2}):
        pass  # a clean exit with nothing recorded: an empty recording
    assert RecordingReader(previous).header == {"run": 2}


async def test_the_file_is_created_once_every_tap_has_its_input_open(tmp_path: Path) -> None:
    path = tmp_path / "r.wmpsrec"
    async with ArrivalRecorder(path, {}) as rec:
        first = RecordingTap(VirtualTransport("a"), rec)
        second = RecordingTap(VirtualTransport("b"), rec)
        async with first:
            assert not rec.opened.is_set()
            assert not path.exists()
            async with second:
                async with asyncio.timeout(10):
                    await rec.opened.wait()
                assert path.exists()


async def test_a_recording_that_cannot_be_created_under_run_record_keeps_serving(
    tmp_path: Path,
) -> None:
    """Creating the file is writing it: a failure is logged once, the input goes on
    delivering, its stats say so, and the error is raised at the end (exit status 1)."""
    frames = [encode_message(Sweep(1, 1, 2, k, 10 * k, 5, 6, 7, 3, 9), k) for k in range(20)]
    rec = ArrivalRecorder(tmp_path / "no" / "such" / "dir.wmpsrec", {})
    tap = RecordingTap(VirtualTransport("uncreatable"), rec)
    seen: dict[str, Any] = {}

    async def serve() -> None:
        async with rec, tap:
            async with asyncio.timeout(10):
                await rec.failed.wait()  # at the input's open, before any frame
                for frame in frames:
                    tap.inner.inject(frame)  # type: ignore[attr-defined]
                got = 0
                while got < len(frames):
                    arrival = await tap.recv()
                    assert arrival is not None
                    got += len(arrival.frames)
            seen.update(tap.stats()["recording"])

    with pytest.raises(RecordingError, match="cannot write recording"):
        await serve()
    assert "No such file" in seen["error"]
    assert (seen["frames"], seen["written_frames"], seen["unrecorded_frames"]) == (0, 0, 20)
