"""The demo: the seed paper's setup emulated, solved and published, poses printed live.

Everything runs as it would on a cell PC: the emulator in its own process
(``wmps-acq sim``, standing in for the signal processor on the network), the
service in this process, a broker (`wmps_acq.demo.broker` or one you name),
and a subscriber that prints each object's poses as they arrive.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import signal
import sys
import time
import tomllib
from collections.abc import Callable, Coroutine
from importlib.resources import files
from pathlib import Path
from typing import Any, TextIO

import aiomqtt

from simulator.scenario import Scenario
from simulator.scene import Scene
from simulator.service_config import service_config_toml
from wmps_acq.config import ServiceConfig
from wmps_acq.demo.broker import free_udp_port
from wmps_acq.errors import TransportError, WmpsError, exception_leaves
from wmps_acq.payloads import PosePayload
from wmps_acq.service.runner import Service

#: Printed poses per object per second at most (the service publishes at ~30 Hz).
PRINT_RATE_HZ = 4.0
DEMO_PREFIX = "wmps/demo"


def default_scenario() -> Path:
    """The seed paper's experiment, shipped with the emulator."""
    return Path(str(files("simulator") / "scenarios" / "liu2013.toml"))


def demo_config(scenario: Scenario, broker: tuple[str, int], udp_port: int) -> ServiceConfig:
    """The service configuration that matches the emulated hardware."""
    text = service_config_toml(
        scenario,
        [{"kind": "udp", "bind": f"127.0.0.1:{udp_port}"}],
        mqtt={"host": broker[0], "port": broker[1], "topic_prefix": DEMO_PREFIX},
    )
    return ServiceConfig.model_validate(tomllib.loads(text))


def format_pose(pose: PosePayload) -> str:
    """One line per pose: where, how sure, and how it was computed."""
    x, y, z = pose.position_mm
    o, p, k = pose.omega_phi_kappa_deg
    sp = max(pose.std_position_mm)
    sr = max(pose.std_rotation_deg)
    return (
        f"{pose.object:<10} t={pose.t:11.3f} s  T=[{x:9.3f} {y:9.3f} {z:9.3f}] mm  "
        f"opk=[{o:8.3f} {p:8.3f} {k:8.3f}] deg  1s<={sp:.3f} mm {sr:.4f} deg  "
        f"{pose.method} {pose.n_planes} planes {pose.source}"
    )


async def print_poses(
    broker: tuple[str, int],
    out: TextIO,
    ready: asyncio.Event,
    clock: Callable[[], float] = time.monotonic,
) -> None:
    """Print each object's poses, at most `PRINT_RATE_HZ` of them per second of ``clock``;
    `TransportError` when the broker cannot be reached or goes away.

    The rate is counted on the host clock, not by the poses' ``t``: every replay of the
    scenario starts the processor clock again, and a limit on ``t`` printed nothing
    until the replay's ``t`` passed the previous one's last.
    """
    last_printed: dict[str, float] = {}
    try:
        async with aiomqtt.Client(broker[0], broker[1]) as client:
            await client.subscribe(f"{DEMO_PREFIX}/objects/+/pose")
            ready.set()
            async for message in client.messages:
                pose = PosePayload.model_validate_json(message.payload)
                now = clock()
                if now - last_printed.get(pose.object, -math.inf) >= 1.0 / PRINT_RATE_HZ:
                    last_printed[pose.object] = now
                    print(format_pose(pose), file=out, flush=True)
    except aiomqtt.MqttError as exc:
        raise TransportError(f"MQTT broker {broker[0]}:{broker[1]}: {exc}") from exc


async def _emulate(scenario_path: Path, udp_port: int, start: asyncio.Event) -> None:
    """Once ``start`` is set (the printer has subscribed: no pose is missed), play the
    scenario again and again in a child process (like a real processor)."""
    await start.wait()
    while True:
        proc = await asyncio.create_subprocess_exec(
            sys.executable, "-m", "wmps_acq.cli", "sim", str(scenario_path),
            "--udp", f"127.0.0.1:{udp_port}",
            stdout=asyncio.subprocess.DEVNULL,
            start_new_session=True,  # Ctrl-C is the demo's to handle, not the child's
        )  # fmt: skip
        try:
            if await proc.wait() != 0:
                raise TransportError(f"the emulator exited with status {proc.returncode}")
        finally:
            if proc.returncode is None:
                proc.terminate()
                await proc.wait()


async def _stop_on_error(
    work: Coroutine[Any, Any, None], stop: asyncio.Event, errors: list[WmpsError]
) -> None:
    """Run ``work``; if it fails, keep the error and stop the demo. The service then shuts
    down as on Ctrl-C (offline status, solver workers ended) instead of being cancelled."""
    try:
        await work
    except WmpsError as exc:
        errors.append(exc)
        stop.set()


def _user_error(group: BaseExceptionGroup[BaseException]) -> BaseException:
    """The error to report for a failed task group: its one `WmpsError` (a port taken, a
    broker refusing), or the group itself when something else went wrong (a bug)."""
    leaves = exception_leaves(group)
    wmps = [e for e in leaves if isinstance(e, WmpsError)]
    return wmps[0] if wmps and len(wmps) == len(leaves) else group


async def run_demo(
    broker: tuple[str, int],
    *,
    scenario_path: Path | None = None,
    seconds: float | None = None,
    out: TextIO = sys.stdout,
) -> None:
    """Run the demo until Ctrl-C / SIGTERM, or for ``seconds``.

    Raises `WmpsError` (`TransportError`: the broker cannot be reached, the emulator
    failed) once the service has shut down.
    """
    path = scenario_path or default_scenario()
    scenario = Scenario.load(path)
    Scene(scenario)  # the emulator's own checks (rotations, move limits): ConfigError now
    udp_port = free_udp_port()
    service = Service(demo_config(scenario, broker, udp_port))
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for signum in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(signum, stop.set)
    if seconds is not None:
        loop.call_later(seconds, stop.set)
    print(
        f"demo: scenario {scenario.name!r} -> UDP 127.0.0.1:{udp_port} -> service -> "
        f"MQTT {broker[0]}:{broker[1]} topic {DEMO_PREFIX}/objects/+/pose (Ctrl-C ends)",
        file=out,
        flush=True,
    )
    errors: list[WmpsError] = []
    try:
        async with asyncio.TaskGroup() as group:
            serving = group.create_task(service.run(stop))
            await service.ready.wait()
            subscribed = asyncio.Event()
            parts = (print_poses(broker, out, subscribed), _emulate(path, udp_port, subscribed))
            tasks = [group.create_task(_stop_on_error(part, stop, errors)) for part in parts]
            await stop.wait()
            for task in tasks:
                task.cancel()
            await serving
    except BaseExceptionGroup as group:
        raise _user_error(group) from None
    finally:
        with contextlib.suppress(Exception):
            for signum in (signal.SIGINT, signal.SIGTERM):
                loop.remove_signal_handler(signum)
    if errors:
        raise errors[0]
