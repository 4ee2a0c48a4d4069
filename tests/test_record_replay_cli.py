"""The `record` and `replay` command lines: exit statuses, outputs, signals, progress."""

from __future__ import annotations

import asyncio
import io
import json
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import pytest

from drivers.recording import RecordingReader
from simulator import Emulator, Scenario
from simulator.outputs import RecordingSink
from simulator.service_config import service_config_toml
from tests.broker import MosquittoBroker, Subscriber
from tests.service_harness import SCENARIOS, free_udp_port
from tests.tracking_scenes import moves, scenario
from wmps_acq.cli import main
from wmps_acq.config import load_config
from wmps_acq.errors import RecordingError
from wmps_acq.service.offline import JsonlSink, Replay
from wmps_acq.service.progress import Progress, human_bytes
from wmps_acq.service.recorder import Recorder
from wmps_acq.service.solving import Encoded

PLAYED_S = 1.2


def _scenario() -> Scenario:
    return Scenario.load(SCENARIOS / "liu2013.toml")


def _config(path: Path, port: int = 5005) -> Path:
    inputs = [{"kind": "udp", "bind": f"127.0.0.1:{port}"}]
    path.write_text(service_config_toml(_scenario(), inputs))
    return path


@pytest.fixture
def recording(tmp_path: Path) -> Path:
    path = tmp_path / "run.wmpsrec"
    sink = RecordingSink(str(path), {"source": "test"})
    for datagram in Emulator(_scenario()).datagrams(PLAYED_S):
        sink.send(datagram)
    sink.close()
    return path


def _env() -> dict[str, str]:
    return {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parent.parent)}


def _without_run(lines: list[str]) -> list[dict[str, object]]:
    return [{k: v for k, v in json.loads(x).items() if k != "run_id"} for x in lines]


def test_replay_command_writes_the_pipeline_payloads(
    recording: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    config = _config(tmp_path / "c.toml")
    out = tmp_path / "poses.jsonl"
    assert main(["replay", str(recording), "--config", str(config), "--jsonl", str(out)]) == 0
    err = capsys.readouterr().err
    assert "replay: 100.0 %" in err
    assert "done" in err
    lines = out.read_text().splitlines()
    assert len(lines) >= 20

    async def direct() -> list[str]:
        buffer = io.BytesIO()
        await Replay(load_config(config), recording, JsonlSink(buffer)).run()
        return buffer.getvalue().decode().splitlines()

    assert _without_run(lines) == _without_run(asyncio.run(direct()))


def test_replay_warns_of_fits_whose_noise_the_configuration_understates(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    """The emulator's angles have 2 arcsec of noise: configured as 1, every fit's chi2
    is 4x what it should be (the variance factor), yet each passes its own test, which
    tolerates 2x; the replay says so, as the service's log would. (The seed scenario's
    target held still, tracking off: only static fits count, and with sigma understated
    the tracker would take the still target for moving.)"""
    still = scenario(moves(0.0), PLAYED_S)
    recording = tmp_path / "still.wmpsrec"
    sink = RecordingSink(str(recording), {"source": "test"})
    for datagram in Emulator(still).datagrams(PLAYED_S):
        sink.send(datagram)
    sink.close()
    config = tmp_path / "c.toml"
    config.write_text(service_config_toml(still, [{"kind": "udp", "bind": "127.0.0.1:5005"}]))
    out = tmp_path / "poses.jsonl"
    args = ["replay", str(recording), "--config", str(config), "--jsonl", str(out)]
    monkeypatch.setenv("WMPS_TRACKING__ENABLED", "false")
    assert load_config(config).solver.sigma_theta_arcsec == still.noise.angle_sigma_arcsec
    assert main(args) == 0
    assert "warning" not in capsys.readouterr().err
    honest_poses = len(out.read_text().splitlines())
    monkeypatch.setenv("WMPS_SOLVER__SIGMA_THETA_ARCSEC", "1.0")
    assert main(args) == 0  # a warning, not a failure
    [warning] = [x for x in capsys.readouterr().err.splitlines() if "warning" in x]
    assert warning.startswith("wmps-acq replay: warning: object target: its static fits' "
                              "variance factor is ")  # fmt: skip
    factor = float(warning.split("variance factor is ")[1].split()[0])
    assert 3.0 < factor < 5.5
    assert len(out.read_text().splitlines()) == honest_poses


async def test_replay_command_publishes_like_run(
    recording: Path, tmp_path: Path, mosquitto: MosquittoBroker
) -> None:
    """The command's MQTT path: online, every pose, a health report, offline; one run_id."""
    config = tmp_path / "c.toml"
    config.write_text(service_config_toml(
        _scenario(), [{"kind": "udp", "bind": "127.0.0.1:5005"}],
        mqtt={"host": mosquitto.host, "port": mosquitto.port, "qos": 1},
    ))
    expected = tmp_path / "expected.jsonl"
    with expected.open("wb") as file:
        await Replay(load_config(config), recording, JsonlSink(file)).run()
    async with Subscriber(mosquitto, ["wmps/#"], client_id="replay-cli") as sub:
        proc = await asyncio.create_subprocess_exec(
            sys.executable, "-m", "wmps_acq.cli", "replay", str(recording),
            "--config", str(config), "--speed", "0",
            stderr=asyncio.subprocess.PIPE, env=_env(),
        )
        _, err = await asyncio.wait_for(proc.communicate(), timeout=60)
        assert proc.returncode == 0, err.decode()
        kinds: list[str] = []
        poses: list[str] = []
        async with asyncio.timeout(10):
            while "offline" not in kinds:
                message = await sub.messages.get()
                assert isinstance(message.payload, bytes)
                topic = str(message.topic)
                if topic.endswith("/pose"):
                    poses.append(message.payload.decode())
                    kinds.append("pose")
                elif topic.endswith("/health"):
                    kinds.append("health")
                else:
                    kinds.append(json.loads(message.payload)["state"])
    assert kinds[0] == "online"
    assert "health" in kinds
    assert _without_run(poses) == _without_run(expected.read_text().splitlines())
    assert len({json.loads(p)["run_id"] for p in poses}) == 1


async def test_a_replay_onto_the_prefix_of_a_running_service_is_refused(
    recording: Path, tmp_path: Path, mosquitto: MosquittoBroker
) -> None:
    """A service's retained online status on the prefix: the replay would mix its poses
    into the live streams and leave its own offline status behind (under the service's
    client id it also knocked the service off the broker), so it exits 2 saying so and
    publishes nothing; with the service gone (offline), it replays."""
    import aiomqtt

    from wmps_acq.payloads import StatusPayload

    config = tmp_path / "c.toml"
    config.write_text(service_config_toml(
        _scenario(), [{"kind": "udp", "bind": "127.0.0.1:5005"}],
        mqtt={"host": mosquitto.host, "port": mosquitto.port, "topic_prefix": "cell7"},
    ))  # fmt: skip
    live = StatusPayload(
        state="online", reason="connected", run_id="0123456789abcdef", version="0.1.0",
        started="2026-12-24T10:00:00Z", host="cell-pc", pid=4242, topic_prefix="cell7",
    )  # fmt: skip
    command = [sys.executable, "-m", "wmps_acq.cli", "replay", str(recording),
               "--config", str(config), "--speed", "0"]  # fmt: skip
    async with aiomqtt.Client(mosquitto.host, mosquitto.port) as client:
        await client.publish("cell7/status", live.to_json(), qos=1, retain=True)
        await client.subscribe("cell7/#", qos=1)  # before the replay: all it would publish
        done = await asyncio.create_subprocess_exec(
            *command, stderr=asyncio.subprocess.PIPE, env=_env()
        )
        _, err = await asyncio.wait_for(done.communicate(), timeout=60)
        assert done.returncode == 2, err.decode()
        assert "a service is online under topic prefix 'cell7' (run 0123456789abcdef on " \
            "cell-pc, pid 4242)" in err.decode()
        # nothing of the refused replay on the prefix: up to a marker sent after it, only
        # the live status (retained) arrives
        await client.publish("cell7/marker", b"", qos=1)
        seen = []
        async with asyncio.timeout(10):
            async for message in client.messages:
                if str(message.topic) == "cell7/marker":
                    break
                seen.append((str(message.topic), message.payload))
        assert seen == [("cell7/status", live.to_json())]
        offline = live.model_copy(update={"state": "offline", "reason": "shutdown"})
        await client.publish("cell7/status", offline.to_json(), qos=1, retain=True)
        done = await asyncio.create_subprocess_exec(
            *command, stderr=asyncio.subprocess.PIPE, env=_env()
        )
        _, err = await asyncio.wait_for(done.communicate(), timeout=60)
        assert done.returncode == 0, err.decode()


async def test_a_replay_beside_a_running_service_leaves_its_connection_alone(
    recording: Path, tmp_path: Path, mosquitto: MosquittoBroker
) -> None:
    """The service's configuration names its client id; a replay of it under another
    prefix connects as that id + "-replay": under the service's own the broker would close
    the service's connection (one session per id). A stand-in holds the service's id
    through the whole replay, and its connection still carries a QoS 1 round trip after."""
    import aiomqtt

    config = tmp_path / "c.toml"
    config.write_text(service_config_toml(
        _scenario(), [{"kind": "udp", "bind": "127.0.0.1:5005"}],
        mqtt={"host": mosquitto.host, "port": mosquitto.port, "topic_prefix": "cell7",
              "client_id": "cell7-service"},
    ))  # fmt: skip
    command = [sys.executable, "-m", "wmps_acq.cli", "replay", str(recording),
               "--config", str(config), "--speed", "0"]  # fmt: skip
    env = {**_env(), "WMPS_MQTT__TOPIC_PREFIX": "replay"}
    async with aiomqtt.Client(mosquitto.host, mosquitto.port, identifier="cell7-service") as svc:
        await svc.subscribe("replay/status", qos=1)
        await svc.subscribe("cell7/alive", qos=1)
        done = await asyncio.create_subprocess_exec(
            *command, stderr=asyncio.subprocess.PIPE, env=env
        )
        _, err = await asyncio.wait_for(done.communicate(), timeout=60)
        assert done.returncode == 0, err.decode()
        await svc.publish("cell7/alive", b"still here", qos=1)  # raises when disconnected
        states = []
        async with asyncio.timeout(10):
            async for message in svc.messages:
                if str(message.topic) == "cell7/alive":
                    break
                assert isinstance(message.payload, bytes)
                states.append(json.loads(message.payload)["state"])
    assert states[-1] == "offline"  # the replay ran, and ended, while the stand-in held on


def test_replay_of_a_damaged_recording_keeps_what_is_around_the_damage(
    recording: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    damaged = tmp_path / "damaged.wmpsrec"
    data = recording.read_bytes()
    middle = len(data) // 2
    damaged.write_bytes(data[:middle] + bytes(2000) + data[middle + 2000 :])  # a zeroed block
    config = _config(tmp_path / "c.toml")
    out = tmp_path / "poses.jsonl"
    assert main(["replay", str(damaged), "--config", str(config), "--jsonl", str(out)]) == 1
    err = capsys.readouterr().err
    assert "1 damaged stretch(es)" in err
    assert "records around them were read" in err
    whole = tmp_path / "whole.jsonl"
    assert main(["replay", str(recording), "--config", str(config), "--jsonl", str(whole)]) == 0
    got = [json.loads(line)["t"] for line in out.read_text().splitlines()]
    expected = [json.loads(line)["t"] for line in whole.read_text().splitlines()]
    assert got[-1] == expected[-1]  # the poses after the damage are there
    assert len(expected) - 4 <= len(got) <= len(expected)


def test_replay_refuses_what_is_not_a_recording_and_bad_speeds(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    config = _config(tmp_path / "c.toml")
    junk = tmp_path / "junk.wmpsrec"
    junk.write_bytes(b"not a recording at all")
    assert main(["replay", str(junk), "--config", str(config), "--jsonl", "-"]) == 1
    assert "bad magic" in capsys.readouterr().err
    assert main(["replay", str(junk), "--config", str(config), "--speed", "-1"]) == 2
    assert "--speed must be >= 0" in capsys.readouterr().err


@pytest.mark.skipif(not Path("/dev/full").exists(), reason="needs /dev/full")
def test_a_replay_output_that_fills_up_is_one_line_not_a_traceback(
    recording: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    config = _config(tmp_path / "c.toml")
    assert main(["replay", str(recording), "--config", str(config), "--jsonl", "/dev/full"]) == 1
    err = capsys.readouterr().err
    assert "cannot write /dev/full: [Errno 28] No space left on device" in err
    assert "Traceback" not in err


def test_a_replay_interrupted_before_its_loop_runs_fails_and_says_so(
    recording: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
) -> None:  # fmt: skip
    """Ctrl-C while the configuration loads: the output is incomplete, so not exit 0."""
    def interrupted(*_: object, **__: object) -> None:
        raise KeyboardInterrupt

    config = _config(tmp_path / "c.toml")
    monkeypatch.setattr("wmps_acq.config.load_config", interrupted)
    out = tmp_path / "p.jsonl"
    assert main(["replay", str(recording), "--config", str(config), "--jsonl", str(out)]) == 1
    assert "wmps-acq replay: interrupted" in capsys.readouterr().err


def test_a_ctrl_c_while_the_commands_load_is_one_line_not_a_traceback(
    capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    """Ctrl-C in the first fraction of a second (the command modules importing): nothing
    started, so not exit 0, and a line instead of a traceback."""
    def interrupted() -> None:
        raise KeyboardInterrupt

    monkeypatch.setattr("wmps_acq.cli.build_parser", interrupted)
    assert main(["replay", "x.wrec", "--config", "c.toml", "--jsonl", "p.jsonl"]) == 1
    assert capsys.readouterr().err == "wmps-acq: interrupted before the command started\n"


async def test_a_replay_interrupted_while_the_broker_is_away_stops_at_once(
    recording: Path, tmp_path: Path
) -> None:
    """The end of a replay waits for the broker to take what is queued (30 s at most):
    a Ctrl-C in that wait ends it at once, and the replay counts as interrupted."""
    from wmps_acq.demo.broker import free_tcp_port
    from wmps_acq.publish import MqttPublisher
    from wmps_acq.service.offline import MqttSink

    config = load_config(_config(tmp_path / "c.toml"))
    mqtt = config.mqtt.model_copy(update={"port": free_tcp_port()})  # nobody listens
    sink = MqttSink(MqttPublisher(mqtt, "run-under-test"))
    stop = asyncio.Event()
    async with asyncio.timeout(10):
        async with sink.running(stop):
            summary = await Replay(config, recording, sink, speed=0.0).run(stop)
            assert not summary.interrupted
            assert len(sink.publisher.outbox) > 0  # all of it still waiting
            asyncio.get_running_loop().call_later(0.2, stop.set)  # Ctrl-C, in the wait
    assert sink.interrupted


async def test_an_interrupted_replay_stops_at_once_and_says_so(
    recording: Path, tmp_path: Path
) -> None:
    config = load_config(_config(tmp_path / "c.toml"))
    stop = asyncio.Event()

    class StopAtFirstPoses:
        poses = 0

        async def emit(self, messages: Sequence[Encoded]) -> None:
            self.poses += sum(m.kind == "pose" for m in messages)
            stop.set()  # as SIGINT would, from the first payloads on

    sink = StopAtFirstPoses()
    summary = await Replay(config, recording, sink, speed=1.0).run(stop)  # real time: 1.2 s
    assert summary.interrupted
    assert 0 < sink.poses == summary.poses < 20
    assert summary.wall_s < PLAYED_S


async def test_record_stops_by_itself_after_the_given_seconds(tmp_path: Path) -> None:
    config = load_config(_config(tmp_path / "c.toml", free_udp_port()))
    started = time.monotonic()
    summary = await Recorder(config, tmp_path / "r.wmpsrec").run(asyncio.Event(), seconds=0.2)
    assert time.monotonic() - started >= 0.2
    assert summary.frames == 0
    assert RecordingReader(tmp_path / "r.wmpsrec").header["command"] == "wmps-acq record"


def test_record_command_exits_0_on_sigterm_with_a_valid_recording(tmp_path: Path) -> None:
    port = free_udp_port()
    config = _config(tmp_path / "c.toml", port)
    out = tmp_path / "out.wmpsrec"
    proc = subprocess.Popen(
        [sys.executable, "-m", "wmps_acq.cli", "record", "--config", str(config), "-o", str(out)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        env=_env(),
    )
    try:
        deadline = time.monotonic() + 30
        while not out.exists():  # created once the input is open
            assert proc.poll() is None, proc.stderr.read() if proc.stderr else ""
            assert time.monotonic() < deadline, "record did not start"
            time.sleep(0.02)  # poll interval of an observable condition
        frames = [f for d in Emulator(_scenario()).datagrams(0.3) for f in d.frames]
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
            for frame in frames:
                sock.sendto(frame, ("127.0.0.1", port))
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 0, err
    assert b"record:" in err
    assert b"done" in err
    reader = RecordingReader(out)
    recorded = [r.frame for r in reader]
    assert recorded == frames[: len(recorded)]  # what arrived before the signal, in order
    assert not reader.truncated
    assert reader.header["inputs"] == [f"udp:127.0.0.1:{port}"]
    assert reader.header["config"]["inputs"][0]["bind"] == f"127.0.0.1:{port}"


def test_record_command_reports_an_input_in_use_without_creating_a_file(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as taken:
        taken.bind(("127.0.0.1", 0))
        config = _config(tmp_path / "c.toml", taken.getsockname()[1])
        out = tmp_path / "out.wmpsrec"
        assert main(["record", "--config", str(config), "-o", str(out), "--seconds", "1"]) == 1
    assert "cannot listen" in capsys.readouterr().err
    assert not out.exists()
    assert main(["record", "--config", str(config), "-o", str(out), "--seconds", "0"]) == 2


async def test_a_recording_that_cannot_be_written_ends_record_with_an_error(
    tmp_path: Path,
) -> None:
    config = load_config(_config(tmp_path / "c.toml", free_udp_port()))
    with pytest.raises(RecordingError, match="cannot write recording"):
        await Recorder(config, tmp_path / "no" / "such" / "dir.wmpsrec").run(asyncio.Event(), 1.0)


@pytest.mark.parametrize("where", ["missing directory", "directory", "name too long"])
def test_run_refuses_a_recording_it_cannot_write_before_it_starts(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], where: str
) -> None:
    """`run --record` with a file that cannot be written: the service ran on, logged the
    writer's error and said it again only at its stop (and a name longer than NAME_MAX
    the same); now one line and exit 2 before anything is opened or connected."""
    record = {
        "missing directory": tmp_path / "no" / "such" / "x.wmpsrec",
        "directory": tmp_path,
        "name too long": tmp_path / ("a" * 400),
    }[where]
    config = _config(tmp_path / "c.toml", free_udp_port())
    assert main(["run", "--config", str(config), "--record", str(record)]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"wmps-acq: --record {record}: ")
    assert len(err.splitlines()) == 1


def test_progress_is_rate_limited_and_ends_with_the_final_line() -> None:
    now = [0.0]
    stream = io.StringIO()
    progress = Progress("replay", stream=stream, interval_s=1.0, clock=lambda: now[0])
    for k in range(30):
        now[0] = k * 0.1
        progress.update(f"step {k}")
    progress.done("finished")
    assert stream.getvalue().splitlines() == [
        "replay: step 0", "replay: step 10", "replay: step 20", "replay: finished"
    ]
    assert (human_bytes(999), human_bytes(1500), human_bytes(2_500_000)) == (
        "999 B", "1.5 kB", "2.5 MB"
    )
