"""The service's life: broker outages, SIGTERM, systemd notifications, bad configuration."""

from __future__ import annotations

import asyncio
import json
import os
import signal
import socket
import sys
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from drivers.virtual import VirtualTransport
from simulator.emulator import Emulator
from simulator.outputs import UdpSink, VirtualSink
from simulator.runner import send
from simulator.scenario import Scenario
from tests.broker import MosquittoBroker, Subscriber
from tests.notify_socket import (
    notifications_until,
    notify_socket,
    pending,
    systemd_listening,
    watchdog_pings_within,
)
from tests.service_harness import (
    SCENARIOS,
    StalledSolver,
    exited,
    free_udp_port,
    play,
    running,
    service_config,
    solver_workers,
    wait_udp_bound,
)
from wmps_acq.cli import main as cli_main
from wmps_acq.config import load_config
from wmps_acq.payloads import HealthPayload, PosePayload, StatusPayload
from wmps_acq.service.runner import Service

ROOT = Path(__file__).resolve().parent.parent
DEPLOY_CONFIG = ROOT / "deploy" / "liu2013.toml"
WAIT_S = 20.0


class _PoseSeqs:
    """Collects the pose seqs and online statuses of one service run from a subscriber."""

    def __init__(self, run_id: str) -> None:
        self.run_id = run_id
        self.seqs: list[int] = []
        self.online = 0
        self.target: int | None = None
        self.first_poses = asyncio.Event()
        self.complete = asyncio.Event()

    def expect(self, total: int) -> None:
        self.target = total
        self._check()

    def _check(self) -> None:
        if self.target is not None and len(set(self.seqs)) >= self.target:
            self.complete.set()

    async def run(self, sub: Subscriber) -> None:
        while True:
            message = await sub.messages.get()
            assert isinstance(message.payload, bytes)
            if str(message.topic).endswith("/status"):
                status = StatusPayload.model_validate_json(message.payload)
                self.online += status.state == "online" and status.run_id == self.run_id
                continue
            pose = PosePayload.model_validate_json(message.payload)
            assert pose.run_id == self.run_id
            self.seqs.append(pose.seq)
            if len(self.seqs) >= 20:
                self.first_poses.set()
            self._check()


async def test_broker_killed_mid_stream_service_recovers_and_every_pose_arrives_once(
    mosquitto: MosquittoBroker,
) -> None:
    scenario = Scenario.load(SCENARIOS / "liu2013.toml")
    emulator = Emulator(scenario)
    port = free_udp_port()
    config = service_config(scenario, mosquitto, [{"kind": "udp", "bind": f"127.0.0.1:{port}"}])
    service = Service(config)
    poses = _PoseSeqs(service.run_id)
    topics = ["wmps/objects/+/pose", "wmps/status"]
    async with (
        Subscriber(mosquitto, topics, client_id="svc-outage") as sub,
        asyncio.timeout(90),
        asyncio.TaskGroup() as group,
    ):
        await mosquitto.saved()  # the subscriber's persistent session survives the kill
        collector = group.create_task(poses.run(sub))
        async with running(service):
            sink = await UdpSink("127.0.0.1", port).open([p.id for p in scenario.processors])
            player = group.create_task(play(emulator, [sink], 3.0))
            await poses.first_poses.wait()
            mosquitto.kill()
            await service.publisher.wait_disconnected()
            await asyncio.sleep(1.5)  # the outage's length, not synchronisation
            during = service.publisher.stats().outbox_depth
            await mosquitto.start_async()
            await player
            sink.close()
        total = service.engine_stats().solved["target"]
        poses.expect(total)
        try:
            async with asyncio.timeout(WAIT_S):
                await poses.complete.wait()
        except TimeoutError:
            missing = sorted(set(range(total)) - set(poses.seqs))
            pytest.fail(f"poses {missing} of {total} never arrived; {service.publisher.stats()}")
        collector.cancel()
    assert during > 0
    assert sorted(set(poses.seqs)) == list(range(total)), "gaps in the seqs"
    assert len(poses.seqs) - total <= service.publisher.window  # only in-flight may repeat
    assert max(Counter(poses.seqs).values()) <= 2
    assert poses.online >= 2  # online republished after the reconnect
    stats = service.publisher.stats()
    assert (stats.reconnects, stats.dropped) == (1, 0)


async def test_sigterm_publishes_offline_exits_0_and_notifies_systemd(
    mosquitto: MosquittoBroker, tmp_path: Path
) -> None:
    """The real command in a subprocess, as systemd runs it (Type=notify, WatchdogSec)."""
    port = free_udp_port()
    notify = notify_socket(tmp_path)
    env = os.environ | {
        "WMPS_MQTT__PORT": str(mosquitto.port),
        "WMPS_MQTT__TOPIC_PREFIX": "cell7",
        "WMPS_INPUTS": json.dumps([{"kind": "udp", "bind": f"127.0.0.1:{port}"}]),
        "NOTIFY_SOCKET": str(tmp_path / "notify.sock"),
        "WATCHDOG_USEC": "400000",
    }
    env.pop("WATCHDOG_PID", None)
    seen: list[str] = []
    async with Subscriber(mosquitto, ["cell7/status"], client_id="sigterm-sub") as sub:
        proc = await asyncio.create_subprocess_exec(
            sys.executable, "-m", "wmps_acq.cli", "run", "--config", str(DEPLOY_CONFIG),
            env=env, stderr=asyncio.subprocess.PIPE,
        )  # fmt: skip
        try:
            async with asyncio.timeout(WAIT_S):
                await notifications_until(notify, "READY=1", seen)
                online = StatusPayload.model_validate_json(_payload(await sub.messages.get()))
                assert online.state == "online"
                await notifications_until(notify, "WATCHDOG=1", seen)
                workers = solver_workers(proc.pid)
                assert len(workers) == 1
                proc.send_signal(signal.SIGTERM)
                await notifications_until(notify, "STOPPING=1", seen)
                assert await proc.wait() == 0
                offline = StatusPayload.model_validate_json(_payload(await sub.messages.get()))
                for worker in workers:  # stopped by the service, not left behind
                    await exited(worker)
        finally:
            if proc.returncode is None:
                proc.kill()
                await proc.wait()
            notify.close()
    assert (offline.state, offline.reason, offline.run_id) == ("offline", "shutdown", online.run_id)
    assert seen.index("READY=1") < seen.index("WATCHDOG=1") < seen.index("STOPPING=1")
    assert proc.stderr is not None
    assert b"Traceback" not in await proc.stderr.read()


async def test_the_watchdog_is_withheld_while_a_hung_broker_takes_nothing(
    mosquitto: MosquittoBroker, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The broker stopped (SIGSTOP): the connection stays up, no QoS 1 publish is
    acknowledged, poses pile up in the outbox: no WATCHDOG=1 until it moves again."""
    notify = systemd_listening(tmp_path, monkeypatch)
    scenario = Scenario.load(SCENARIOS / "liu2013.toml")
    emulator = Emulator(scenario)
    config = service_config(
        scenario, mosquitto, [{"kind": "udp", "bind": "127.0.0.1:0"}], workers=0,
        mqtt={"host": mosquitto.host, "port": mosquitto.port, "qos": 1, "keepalive_s": 60},
    )  # fmt: skip
    service = Service(config, transports=[VirtualTransport("watchdog-outbox")])
    datagrams = list(emulator.datagrams(2.5))  # computed first: it would hold up the loop
    try:
        async with running(service):
            playing = asyncio.create_task(send(datagrams, [VirtualSink("watchdog-outbox")]))
            try:
                assert await watchdog_pings_within(notify, 0.4) >= 2  # poses flow: fed
                mosquitto.pause()
                try:
                    await watchdog_pings_within(notify, 0.3)  # one interval to notice
                    assert await watchdog_pings_within(notify, 0.5) == 0  # withheld
                    stats = service.publisher.stats()
                    assert stats.connected
                    assert stats.outbox_depth > 0
                finally:
                    mosquitto.resume()
                assert await watchdog_pings_within(notify, 0.5) >= 2  # moving again: fed
            finally:
                playing.cancel()
    finally:
        notify.close()


async def test_the_watchdog_waits_out_the_batch_timeout_before_it_is_withheld(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A solver busy with one batch keeps the watchdog fed while the service can still
    replace it itself (`batch_timeout_s`), and starves it once that time and one more
    watchdog interval have passed: then only systemd can help."""
    notify = systemd_listening(tmp_path, monkeypatch)
    config = load_config(DEPLOY_CONFIG)
    config = config.model_copy(update={"solver": config.solver.model_copy(
        update={"workers": 0, "batch_timeout_s": 0.6}
    )})  # fmt: skip
    service = Service(config)
    stalled = StalledSolver()
    service.solvers[0] = stalled
    watchdog = asyncio.create_task(service._watchdog())
    solving = None
    try:
        assert await watchdog_pings_within(notify, 0.5) >= 2  # idle: fed
        solving = asyncio.create_task(stalled.solve([]))
        await stalled.first_batch.wait()
        assert await watchdog_pings_within(notify, 0.5) >= 2  # within the batch timeout: fed
        await watchdog_pings_within(notify, 0.5)  # the timeout and one interval pass
        assert await watchdog_pings_within(notify, 0.5) == 0  # then withheld
        stalled.resume.set()
        await solving
        assert await watchdog_pings_within(notify, 0.5) >= 2  # the batch ended: fed again
    finally:
        if solving is not None:
            solving.cancel()
        watchdog.cancel()
        service._notifier.close()
        notify.close()


async def test_the_solver_worker_does_not_outlive_a_killed_service(
    mosquitto: MosquittoBroker, tmp_path: Path
) -> None:
    """SIGKILL leaves the service no chance to stop its worker: the closed pipe must."""
    notify = notify_socket(tmp_path)
    env = os.environ | {
        "WMPS_MQTT__PORT": str(mosquitto.port),
        "WMPS_INPUTS": json.dumps([{"kind": "udp", "bind": f"127.0.0.1:{free_udp_port()}"}]),
        "NOTIFY_SOCKET": str(tmp_path / "notify.sock"),
    }
    proc = await asyncio.create_subprocess_exec(
        sys.executable, "-m", "wmps_acq.cli", "run", "--config", str(DEPLOY_CONFIG), env=env,
    )  # fmt: skip
    try:
        async with asyncio.timeout(WAIT_S):
            await notifications_until(notify, "READY=1", [])
            workers = solver_workers(proc.pid)
            assert len(workers) == 1  # [solver] workers = 1 by default
            proc.kill()
            await proc.wait()
            await exited(workers[0])
    finally:
        if proc.returncode is None:
            proc.kill()
            await proc.wait()
        notify.close()


def _payload(message: object) -> bytes:
    payload = getattr(message, "payload", None)
    assert isinstance(payload, bytes)
    return payload


@pytest.mark.parametrize(
    ("patch", "key_path"),
    [
        ("[[transmitters]]\nid = 1\nn1 = [0.0, 0.0, 1.0]\n", "transmitters[2].n1"),
        ("[mqtt]\nqos = 3\n", "mqtt"),
    ],
)
def test_run_with_a_bad_configuration_exits_2_naming_the_key(
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
    patch: str,
    key_path: str,
) -> None:
    notify = systemd_listening(tmp_path, monkeypatch)
    text = DEPLOY_CONFIG.read_text()
    if patch.startswith("[mqtt]"):
        text = text.replace("qos = 1 ", "qos = 3 ")
    else:
        text += "\n" + patch
    bad = tmp_path / "bad.toml"
    bad.write_text(text)
    assert cli_main(["run", "--config", str(bad)]) == 2
    err = capsys.readouterr().err
    assert str(bad) in err
    assert key_path in err
    assert "Traceback" not in err
    assert pending(notify) == []  # exited before READY=1: systemd sees a failed start
    notify.close()


@pytest.mark.parametrize(
    "kind", ["udp port taken", "serial device missing", "solver worker cannot start"]
)
def test_run_that_cannot_open_an_input_or_start_a_worker_exits_1_before_ready(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch,
    kind: str,
) -> None:  # fmt: skip
    notify = systemd_listening(tmp_path, monkeypatch)
    taken = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    taken.bind(("127.0.0.1", 0))
    try:
        port = taken.getsockname()[1]
        if kind == "udp port taken":
            inputs, named = [{"kind": "udp", "bind": f"127.0.0.1:{port}"}], str(port)
        elif kind == "serial device missing":
            device = str(tmp_path / "ttyUSB7")  # no such device
            inputs, named = [{"kind": "serial", "port": device}], device
        else:  # what a fork the kernel refuses, or an interpreter removed, looks like
            named = str(tmp_path / "no-such-python")
            monkeypatch.setattr(sys, "executable", named)
            inputs = [{"kind": "udp", "bind": "127.0.0.1:0"}]
        monkeypatch.setenv("WMPS_INPUTS", json.dumps(inputs))
        assert cli_main(["run", "--config", str(DEPLOY_CONFIG)]) == 1
    finally:
        taken.close()
    err = capsys.readouterr().err
    assert named in err
    assert "Traceback" not in err
    assert len(err.strip().splitlines()) == 1  # one clear line
    assert pending(notify) == []  # exited before READY=1
    notify.close()


HEALTH_S = 0.5


async def test_health_reports_what_the_emulator_sent(mosquitto: MosquittoBroker) -> None:
    scenario = Scenario.load(SCENARIOS / "liu2013.toml")
    emulator = Emulator(scenario)
    port = free_udp_port()
    config = service_config(
        scenario,
        mosquitto,
        [{"kind": "udp", "bind": f"127.0.0.1:{port}"}],
        mqtt={"host": mosquitto.host, "port": mosquitto.port, "health_interval_s": HEALTH_S},
    )
    service = Service(config)
    uptimes: list[float] = []
    async with (
        Subscriber(mosquitto, ["wmps/health"], client_id="health-sub") as sub,
        running(service),
    ):
        sink = await UdpSink("127.0.0.1", port).open([p.id for p in scenario.processors])
        try:
            await play(emulator, [sink], 1.5)
        finally:
            sink.close()
        async with asyncio.timeout(WAIT_S):
            while True:  # the first report composed after everything arrived
                message = await sub.messages.get()
                assert isinstance(message.payload, bytes)
                health = HealthPayload.model_validate_json(message.payload)
                uptimes.append(health.uptime_s)
                if health.frames >= emulator.stats.frames_sent and len(uptimes) >= 5:
                    break
    # the contract's "at least every 5 s": the interval bounds the gap between reports
    # (a sleep of the whole interval made every gap a little longer)
    assert 0.9 * HEALTH_S < float(np.median(np.diff(uptimes))) < HEALTH_S, uptimes
    assert health.run_id == service.run_id
    assert health.frames == emulator.stats.frames_sent
    assert health.crc_errors == 0
    assert health.lost_frames == 0
    assert set(health.sweeps_per_transmitter) == {1, 2}
    assert sum(health.sweeps_per_transmitter.values()) == emulator.stats.sweeps_sent
    assert health.poses_per_object["target"] > 30
    assert health.assembler["sweeps_in"] == emulator.stats.sweeps_sent
    accepted, warmup = health.assembler["sweeps_accepted"], health.assembler["warmup_discards"]
    assert isinstance(accepted, int)
    assert isinstance(warmup, int)
    assert accepted + warmup == emulator.stats.sweeps_sent  # only the first 0.1 s is unused
    assert health.assembler["late"] == 0
    engine_solved = health.engine["solved"]
    assert isinstance(engine_solved, dict)
    assert engine_solved["target"] == health.poses_per_object["target"]
    assert health.mqtt is not None
    assert health.mqtt.connected


async def test_run_with_record_then_replay_gives_the_published_poses(
    mosquitto: MosquittoBroker, tmp_path: Path
) -> None:
    """`run --record FILE` in a subprocess, then `replay FILE --jsonl`: the same poses."""
    scenario = Scenario.load(SCENARIOS / "liu2013.toml")
    port = free_udp_port()
    overrides = {
        "WMPS_MQTT__PORT": str(mosquitto.port),
        "WMPS_MQTT__TOPIC_PREFIX": "rec",
        "WMPS_INPUTS": json.dumps([{"kind": "udp", "bind": f"127.0.0.1:{port}"}]),
    }
    recording = tmp_path / "live.wrec"
    async with Subscriber(mosquitto, ["rec/objects/+/pose"], client_id="rec-sub") as sub:
        proc = await asyncio.create_subprocess_exec(
            sys.executable, "-m", "wmps_acq.cli", "run", "--config", str(DEPLOY_CONFIG),
            "--record", str(recording), env=os.environ | overrides,
        )  # fmt: skip
        try:
            async with asyncio.timeout(WAIT_S):
                await wait_udp_bound(port)
                sink = await UdpSink("127.0.0.1", port).open([p.id for p in scenario.processors])
                try:
                    await play(Emulator(scenario), [sink], 1.5)
                finally:
                    sink.close()
                live = [json.loads(_payload(await sub.messages.get())) for _ in range(30)]
                proc.send_signal(signal.SIGTERM)
                assert await proc.wait() == 0
        finally:
            if proc.returncode is None:
                proc.kill()
                await proc.wait()
    out = tmp_path / "replayed.jsonl"
    replay = await asyncio.create_subprocess_exec(
        sys.executable, "-m", "wmps_acq.cli", "replay", str(recording),
        "--config", str(DEPLOY_CONFIG), "--jsonl", str(out), env=os.environ | overrides,
    )  # fmt: skip
    async with asyncio.timeout(WAIT_S):
        assert await replay.wait() == 0
    replayed = {p["seq"]: p for p in map(json.loads, out.read_text().splitlines())}
    offset = live[0]["seq"] - min(replayed)
    differing = ("run_id", "seq", "t_unix")  # a replay has no wall time (docs/record-replay.md)
    for pose in live:
        again = replayed[pose["seq"] - offset]
        assert "t_unix" not in again
        assert {k: v for k, v in again.items() if k not in differing} == {
            k: v for k, v in pose.items() if k not in differing
        }


