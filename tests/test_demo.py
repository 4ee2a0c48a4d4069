"""The README's first command: the demo shows live poses and ends cleanly."""

from __future__ import annotations

import asyncio
import contextlib
import importlib.util
import io
import itertools
import signal
import socket
import sys
from pathlib import Path

import aiomqtt
import pytest

from tests.broker import MosquittoBroker, Subscriber
from wmps_acq.cli import main
from wmps_acq.demo import broker as demo_broker
from wmps_acq.demo.run import default_scenario, print_poses
from wmps_acq.payloads import PosePayload

WAIT_S = 30.0


async def test_demo_publishes_and_prints_poses_then_ends_on_sigint(
    mosquitto: MosquittoBroker,
) -> None:
    async with Subscriber(mosquitto, ["wmps/demo/objects/+/pose"], client_id="demo-sub") as sub:
        proc = await asyncio.create_subprocess_exec(
            sys.executable, "-m", "wmps_acq.cli", "demo",
            "--broker", f"{mosquitto.host}:{mosquitto.port}",
            stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.PIPE,
        )  # fmt: skip
        try:
            async with asyncio.timeout(WAIT_S):
                poses = [await sub.messages.get() for _ in range(10)]
                proc.send_signal(signal.SIGINT)  # what Ctrl-C does
                stdout, stderr = await proc.communicate()
        finally:
            if proc.returncode is None:
                proc.kill()
                await proc.wait()
    assert proc.returncode == 0, stderr.decode()
    payloads = [
        PosePayload.model_validate_json(m.payload) for m in poses if isinstance(m.payload, bytes)
    ]
    assert len(payloads) == len(poses)
    assert {p.object for p in payloads} == {"target"}
    # The emulated target stands at (3240, 2260, 0) mm for the first 2 s.
    assert all(abs(p.position_mm[0] - 3240.0) < 0.5 for p in payloads)
    printed = [line for line in stdout.decode().splitlines() if line.startswith("target")]
    assert printed, stdout.decode()
    assert "3240." in printed[0]
    assert b"Traceback" not in stderr


@pytest.mark.skipif(importlib.util.find_spec("iotcore") is None, reason="iotcore not installed")
def test_demo_falls_back_to_the_pip_broker_without_mosquitto(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setattr(demo_broker, "find_mosquitto", lambda: None)
    with demo_broker.local_broker() as (port, description):
        assert description.startswith("iotcore")
        with socket.create_connection(("127.0.0.1", port), timeout=2.0):
            pass


async def test_demo_with_an_unreachable_broker_says_so_without_a_traceback() -> None:
    """A wrong --broker: the printer's subscription is refused, the demo stops the service
    and ends with status 1 and one line naming the broker (it printed an exception group)."""
    address = f"127.0.0.1:{demo_broker.free_tcp_port()}"  # nobody listens there
    proc = await asyncio.create_subprocess_exec(
        sys.executable, "-m", "wmps_acq.cli", "demo", "--broker", address,
        stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.PIPE,
    )  # fmt: skip
    try:
        async with asyncio.timeout(WAIT_S):
            _, stderr = await proc.communicate()
    finally:
        if proc.returncode is None:
            proc.kill()
            await proc.wait()
    assert proc.returncode == 1, stderr.decode()
    assert b"Traceback" not in stderr
    assert f"wmps-acq demo: MQTT broker {address}:".encode() in stderr


def test_demo_refuses_a_scenario_the_emulator_cannot_play(
    mosquitto: MosquittoBroker, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A move shorter than the limits allow: exit 2 naming it, before anything starts (the
    emulator child failed, and the demo ended with an exception group)."""
    bad = tmp_path / "bad.toml"
    bad.write_text(default_scenario().read_text().replace("move_s = 3.0", "move_s = 0.1", 1))
    broker = f"{mosquitto.host}:{mosquitto.port}"
    assert main(["demo", "--broker", broker, "--scenario", str(bad), "--seconds", "20"]) == 2
    assert "move_s = 0.1 s is shorter" in capsys.readouterr().err


class _Lines(io.StringIO):
    """The demo's terminal: its lines, and an event once one contains ``until``."""

    def __init__(self, until: str) -> None:
        super().__init__()
        self.until = until
        self.seen = asyncio.Event()

    def write(self, text: str) -> int:
        if self.until in text:
            self.seen.set()
        return super().write(text)


def _pose(seq: int, t: float) -> str:
    identity = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))
    return PosePayload(
        object="target", run_id="r", seq=seq, t=t, position_mm=(3240.0, 2260.0, 0.0),
        rotation=identity, quaternion_wxyz=(1.0, 0.0, 0.0, 0.0),
        omega_phi_kappa_deg=(0.0, 0.0, 0.0), method="all_planes", receivers=("1:1",),
        n_planes=24, rms_residual_mm=0.01, std_position_mm=(0.01, 0.01, 0.01),
        std_rotation_deg=(0.001, 0.001, 0.001), source="cycle",
    ).model_dump_json()  # fmt: skip


async def test_demo_keeps_printing_when_the_scenario_replays(mosquitto: MosquittoBroker) -> None:
    """The emulator plays the scenario again and again, each time from the same processor
    clock: the poses' t jumps back. One second of host time apart, every pose is printed
    (limited on t, the demo printed nothing during a whole replay)."""
    times = [1280.9, 1234.6, 1234.9, 1e6]  # the end of a run, the next run, a last one
    out = _Lines(until="t=1000000.000")
    ticks = itertools.count()
    ready = asyncio.Event()
    broker = (mosquitto.host, mosquitto.port)
    printer = asyncio.create_task(print_poses(broker, out, ready, clock=lambda: next(ticks)))
    try:
        async with asyncio.timeout(WAIT_S):
            await ready.wait()
            async with aiomqtt.Client(*broker) as client:
                for seq, t in enumerate(times):
                    await client.publish("wmps/demo/objects/target/pose", _pose(seq, t))
            await out.seen.wait()
    finally:
        printer.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await printer
    printed = [line.split("t=")[1].split()[0] for line in out.getvalue().splitlines()]
    assert printed == [f"{t:.3f}" for t in times]
