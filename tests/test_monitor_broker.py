"""`wmps-acq monitor` against a real mosquitto: crafted payloads, the real service with
the emulator, and the command line as a process."""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import re
import shlex
import shutil
import sys
import time
from collections.abc import AsyncIterator, Callable
from pathlib import Path

import aiomqtt
import pytest

from simulator.emulator import Emulator
from simulator.outputs import UdpSink
from simulator.scenario import Scenario
from simulator.service_config import service_config_toml
from tests.broker import MosquittoBroker, Subscriber
from tests.service_harness import (
    SCENARIOS,
    free_udp_port,
    play,
    poses_until,
    running,
    service_config,
)
from tests.test_client_broker import (
    PREFIX,
    TOPICS,
    WAIT_S,
    crafted_pose,
    crafted_status,
    poses,
    publish,
)
from tests.test_monitor_view import health
from wmps_acq.cli import build_parser
from wmps_acq.cli import main as cli_main
from wmps_acq.client import WmpsClient
from wmps_acq.client.live_view import LiveView
from wmps_acq.commands.monitor import REDRAW, build, watch
from wmps_acq.service.runner import Service

Frames = asyncio.Queue[str]


def monitor_args(*argv: str) -> tuple[WmpsClient, LiveView]:
    return build(build_parser().parse_args(["monitor", "--refresh", "0.05", *argv]))


@contextlib.asynccontextmanager
async def monitoring(client: WmpsClient, view: LiveView, *, tty: bool) -> AsyncIterator[Frames]:
    """`watch` running until the block ends; yields the queue of frames it writes."""
    frames: Frames = asyncio.Queue()
    task = asyncio.create_task(watch(client, view, frames.put_nowait, tty=tty, refresh_s=0.05))
    try:
        async with asyncio.timeout(WAIT_S):
            await client.wait_connected()
        yield frames
    finally:
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task


def shown_seq(text: str) -> int:
    """The seq of the target's line in a line-mode frame (-1 without one)."""
    match = re.search(r"^target seq=(\d+) ", text, re.MULTILINE)
    return -1 if match is None else int(match.group(1))


async def frame_where(frames: Frames, condition: Callable[[str], bool]) -> str:
    """The first frame written that satisfies `condition` (TimeoutError after WAIT_S)."""
    async with asyncio.timeout(WAIT_S):
        while not condition(text := await frames.get()):
            pass
    return text


async def test_screen_shows_published_pose_status_health_and_gap(
    mosquitto: MosquittoBroker,
) -> None:
    client, view = monitor_args(
        "--host", mosquitto.host, "--port", str(mosquitto.port), "--topic-prefix", PREFIX
    )
    async with monitoring(client, view, tty=True) as frames:
        async with aiomqtt.Client(mosquitto.host, mosquitto.port) as pub:
            for report in (health(10.0, {1: 1000, 2: 700}), health(12.0, {1: 1300, 2: 900})):
                await pub.publish(TOPICS.health, report.to_json(), qos=1)
        await publish(mosquitto, poses("run-a", [0, 1, 2, 2, 6]))
        text = await frame_where(frames, lambda t: "seq 6" in t)
    assert text.startswith(REDRAW)
    pose = crafted_pose("run-a", 6)
    x, y, z = pose.position_mm
    omega, phi, kappa = pose.omega_phi_kappa_deg
    assert "target  seq 6  method six_point  source cycle  run run-a" in text
    assert f"{x:11.3f} {y:11.3f} {z:11.3f}" in text
    assert f"{omega:11.4f} {phi:11.4f} {kappa:11.4f}" in text
    assert "0.0110      0.0120      0.0130" in text  # sigma position
    assert "gaps 1 (missing 3)" in text
    assert "received 7  duplicates dropped 1  gaps 1 (missing 3)" in text
    assert "1:1 100%  1:2 100%  1:3 100%" in text
    assert "T1 150.0/s (1300)  T2 100.0/s (900)" in text
    assert "broker connected" in text


async def test_lines_report_broker_and_service_state_changes(mosquitto: MosquittoBroker) -> None:
    client, view = monitor_args(
        "--host", mosquitto.host, "--port", str(mosquitto.port), "--topic-prefix", PREFIX
    )
    async with aiomqtt.Client(mosquitto.host, mosquitto.port) as pub:
        await pub.publish(TOPICS.status, crafted_status().to_json(), qos=1, retain=True)
    online = "# broker connected; service ONLINE (connected)  run run-a  v1.2.3  cell-pc pid 4242"
    async with monitoring(client, view, tty=False) as frames:
        await frame_where(frames, lambda t: t.startswith(online))
        mosquitto.kill()
        text = await frame_where(frames, lambda t: t.startswith("# broker DISCONNECTED"))
    assert text.startswith("# broker DISCONNECTED; service ONLINE (connected)  run run-a")


async def test_lines_show_when_a_stream_stops(mosquitto: MosquittoBroker) -> None:
    """A log gets lines only when something changes; a stream that stops is such a
    change, so its line is printed again, marked STALE (before, nothing was printed
    and the log's last word was the last pose, as if all were well)."""
    client, view = monitor_args(
        "--host", mosquitto.host, "--port", str(mosquitto.port), "--topic-prefix", PREFIX
    )
    async with monitoring(client, view, tty=False) as frames:
        await publish(mosquitto, poses("run-a", [0]))
        fresh = await frame_where(frames, lambda t: shown_seq(t) == 0)
        stale = await frame_where(frames, lambda t: shown_seq(t) == 0)
    assert not fresh.rstrip("\n").endswith("STALE")
    assert stale.rstrip("\n").endswith(" STALE")


async def test_lines_show_the_real_service_poses(
    mosquitto: MosquittoBroker, tmp_path: Path
) -> None:
    """Emulator -> UDP -> service -> mosquitto -> monitor (configured by the same file)."""
    scenario = Scenario.load(SCENARIOS / "liu2013.toml")
    emulator = Emulator(scenario)
    port = free_udp_port()
    inputs = [{"kind": "udp", "bind": f"127.0.0.1:{port}"}]
    config_file = tmp_path / "service.toml"
    mqtt = {"host": mosquitto.host, "port": mosquitto.port}
    config_file.write_text(service_config_toml(scenario, inputs, mqtt=mqtt), encoding="utf-8")
    client, view = monitor_args("--config", str(config_file))
    async with (
        Subscriber(mosquitto, ["wmps/objects/+/pose"], client_id="monitor-e2e") as sub,
        running(Service(service_config(scenario, mosquitto, inputs))),
        monitoring(client, view, tty=False) as frames,
    ):
        sink = await UdpSink("127.0.0.1", port).open([p.id for p in scenario.processors])
        try:
            await play(emulator, [sink], seconds=1.0)
        finally:
            sink.close()
        published = await poses_until(sub, emulator.truth.clock(1).seconds(0.9))
        # The monitor shows the latest pose, which may already be a later one.
        text = await frame_where(frames, lambda t: shown_seq(t) >= published[-1]["seq"])
        seq = shown_seq(text)
        while published[-1]["seq"] < seq:
            message = await sub.get(WAIT_S)
            if "/pose" in str(message.topic):
                published.append(json.loads(message.payload))
    line = next(x for x in text.splitlines() if x.startswith(f"target seq={seq} "))
    pose = next(p for p in published if p["seq"] == seq)
    xyz = " ".join(f"{v:.3f}" for v in pose["position_mm"])
    opk = " ".join(f"{v:.4f}" for v in pose["omega_phi_kappa_deg"])
    std = " ".join(f"{v:.4f}" for v in pose["std_position_mm"])
    assert f"method={pose['method']} source={pose['source']}" in line
    assert f"xyz_mm=[{xyz}] opk_deg=[{opk}] std_mm=[{std}]" in line
    assert f"receivers={','.join(pose['receivers'])}" in line
    assert view.objects["target"].receivers[:6] == [f"1:{c}" for c in range(1, 7)]  # config
    rate = view.objects["target"].arrivals.rate_hz(time.monotonic())
    assert rate is not None
    assert rate > 10.0  # the scenario's cycle rate is tens of Hz
    assert client.stats.duplicates == client.stats.gaps == 0


async def run_process(*argv: str) -> tuple[int, str, str]:
    """``python argv...`` as its own process: (exit status, stdout, stderr)."""
    return await run_process_argv(sys.executable, *argv)


async def run_process_argv(*argv: str) -> tuple[int, str, str]:
    """``argv`` as its own process: (exit status, stdout, stderr)."""
    proc = await asyncio.create_subprocess_exec(
        *argv,
        stdout=asyncio.subprocess.PIPE,
        stderr=asyncio.subprocess.PIPE,
    )
    async with asyncio.timeout(30):
        out, err = await proc.communicate()
    assert proc.returncode is not None
    return proc.returncode, out.decode(), err.decode()


async def run_monitor(*argv: str) -> tuple[int, str, str]:
    return await run_process("-m", "wmps_acq.cli", "monitor", *argv)


async def publish_until_done(broker: MosquittoBroker, process: asyncio.Task[object]) -> None:
    """Publish poses seq 0, 1, ... every 50 ms until `process` has ended.

    A process connects at a moment the test cannot observe, so the stream simply
    goes on until the process has seen what it waits for.
    """
    async with aiomqtt.Client(broker.host, broker.port) as pub:
        seq = 0
        while not process.done():
            await pub.publish(TOPICS.pose("target"), crafted_pose("run-a", seq).to_json(), qos=1)
            seq += 1
            await asyncio.sleep(0.05)  # publishing rate, not synchronisation


async def test_command_once_prints_lines_when_not_a_tty(mosquitto: MosquittoBroker) -> None:
    args = ["--host", mosquitto.host, "--port", str(mosquitto.port), "--topic-prefix", PREFIX]
    monitor = asyncio.create_task(run_monitor(*args, "--once", "--seconds", "20"))
    await publish_until_done(mosquitto, monitor)
    status, out, err = await monitor
    assert status == 0, err
    assert REDRAW not in out
    state, line = out.splitlines()  # a state line, then the object's line
    assert state == "# broker connected; service: no status received"
    x, y, z = crafted_pose("run-a", shown_seq(line)).position_mm
    assert f"xyz_mm=[{x:.3f} {y:.3f} {z:.3f}]" in line
    assert "method=six_point" in line


async def test_command_piped_into_a_reader_that_stops_ends_quietly(
    mosquitto: MosquittoBroker,
) -> None:
    """`wmps-acq monitor | head -n 1`: the next write finds the pipe closed. That is
    the reader's choice, not an error: exit 0, no traceback (was an ExceptionGroup
    of BrokenPipeError, exit 1)."""
    monitor = [sys.executable, "-m", "wmps_acq.cli", "monitor", "--refresh", "0.05"]
    args = ["--host", mosquitto.host, "--port", str(mosquitto.port), "--topic-prefix", PREFIX]
    pipeline = f"{shlex.join(monitor + args)} | head -n 1; exit ${{PIPESTATUS[0]}}"
    process = asyncio.create_task(run_process_argv("bash", "-c", pipeline))
    await publish_until_done(mosquitto, process)
    status, out, err = await process
    assert out.startswith("# broker connected")  # what head let through
    assert status == 0, err
    assert "Traceback" not in err
    assert "Exception ignored" not in err  # not even at the interpreter's final flush


async def test_command_without_poses_exits_1(mosquitto: MosquittoBroker) -> None:
    status, out, err = await run_monitor(
        "--host", mosquitto.host, "--port", str(mosquitto.port), "--seconds", "0.3"
    )
    assert status == 1
    assert out.splitlines()
    assert all(line.startswith("# broker ") for line in out.splitlines())  # no pose line
    assert "no pose received" in err


async def test_command_rejects_a_bad_config_with_status_2(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text(json.dumps({"mqtt": 1}), encoding="utf-8")
    status, _, err = await run_monitor("--config", str(bad), "--seconds", "1")
    assert status == 2
    assert str(bad) in err


async def test_command_rejects_a_wildcard_prefix_with_status_2() -> None:
    status, _, err = await run_monitor("--topic-prefix", "cell/#", "--seconds", "1")
    assert status == 2
    assert "wildcards" in err


async def test_command_rejects_a_port_out_of_range_with_status_2() -> None:
    """--port -1 printed a traceback at every retry, for ever; 65536 + P connected to P."""
    for port in ("-1", "0", "65536"):
        status, _, err = await run_monitor("--port", port, "--seconds", "5")
        assert status == 2, err
        assert "port must be an integer in 1..65535" in err
        assert "Traceback" not in err


def test_command_rejects_non_finite_or_non_positive_seconds_with_status_2(
    capsys: pytest.CaptureFixture[str],
) -> None:
    """--seconds nan never ended and --window nan never pruned (NaN <= 0 is false).
    (In-process: refused before anything connects; the port test runs the real CLI.)"""
    for option in ("--refresh", "--window", "--seconds"):
        for value in ("nan", "inf", "-inf", "0", "-1"):
            status = cli_main(["monitor", "--seconds", "5", f"{option}={value}"])
            err = capsys.readouterr().err
            assert status == 2, (option, value, err)
            assert f"{option} must be a positive number of seconds" in err


async def test_screen_frames_fit_the_terminal(
    mosquitto: MosquittoBroker, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The redraw ignored the terminal size: frames taller or wider than it scrolled."""
    monkeypatch.setattr(shutil, "get_terminal_size", lambda *_: os.terminal_size((50, 12)))
    client, view = monitor_args(
        "--host", mosquitto.host, "--port", str(mosquitto.port), "--topic-prefix", PREFIX
    )
    async with monitoring(client, view, tty=True) as frames:
        await publish(mosquitto, poses("run-a", [0]) + poses("run-a", [0], name="tool"))
        text = await frame_where(frames, lambda t: "more lines" in t)
    lines = text.removeprefix(REDRAW).splitlines()
    assert len(lines) == 11
    assert max(map(len, lines)) <= 50
    assert lines[0].startswith("wmps-acq monitor")
    assert re.fullmatch(r"\.\.\. \d+ more lines", lines[-1])


async def test_command_piped_into_a_reader_that_left_ends_though_nothing_is_written(
    mosquitto: MosquittoBroker,
) -> None:
    """Line mode writes only on a change: with a quiet stream no write met the closed
    pipe, and `wmps-acq monitor | head -1` never ended. The pipe is polled at each
    refresh: exit 0 soon after the reader left, no traceback."""
    monitor = [sys.executable, "-m", "wmps_acq.cli", "monitor", "--refresh", "0.05"]
    args = ["--host", mosquitto.host, "--port", str(mosquitto.port), "--topic-prefix", PREFIX]
    reader = "grep -m 1 'broker connected'"  # leaves after the line, with nothing more to come
    pipeline = f"{shlex.join([*monitor, *args, '--seconds', '20'])} | {reader}"
    start = time.monotonic()
    status, out, err = await run_process_argv("bash", "-c", f"{pipeline}; exit ${{PIPESTATUS[0]}}")
    assert time.monotonic() - start < 10.0  # not the --seconds bound
    assert out.startswith("# broker connected")
    assert status == 0, err
    assert "Traceback" not in err
    assert "no pose received" not in err
