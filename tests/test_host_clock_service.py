"""t_unix end to end: emulator -> UDP -> the live service -> a real mosquitto, and replay.

The emulator's processor clock runs with an offset (1234.5 s) and a 40 ppm drift; the
network adds no latency. `simulator.runner.send` releases each datagram when the host's
monotonic clock reaches ``start + host_time_s``, and a datagram's host_time_s is the true
time at which the processor emitted it: so the true instant T of the emulation is the
host's monotonic ``start + T``, and a pose describing processor time t should carry
``t_unix = start + true_time(t) + (time.time() - time.monotonic())``.

What t_unix cannot see is the heartbeats' own delay beyond that: the event loop's wake-up
for the sleep before a send (epoll waits in whole milliseconds, rounded up: 0-1 ms
late), the loopback send and the service's receive stamp. The fit keeps the fastest
heartbeats, so t_unix is late by their delay, under a millisecond here; 3 ms leaves room
for a loaded machine. It is early only by the fit's error: 12 heartbeats here, and the
hull edge that sets the drift joins two of them ~5-10 s apart, so their delays'
difference (the loop's wake-up, up to ~1 ms on a loaded machine) tilts it by up to
100-200 ppm, moving the line by up to about that difference at the poses' instants: 1 ms
allowed. (A heartbeat merged into an earlier datagram's arrival also took that one's
receive time: 0.76 ms early was measured in a full suite run before each heartbeat got
an arrival of its own.)
"""

from __future__ import annotations

import json
import time
from pathlib import Path

from simulator.emulator import Emulator
from simulator.outputs import UdpSink
from simulator.runner import send as send_datagrams
from simulator.scenario import Scenario
from tests.broker import MosquittoBroker, Subscriber
from tests.service_harness import SCENARIOS, free_udp_port, poses_until, running, service_config
from wmps_acq.assembler.host_clock import MIN_SAMPLES
from wmps_acq.service.inputs import transport_for
from wmps_acq.service.offline import JsonlSink, Replay
from wmps_acq.service.recorder import ArrivalRecorder, RecordingTap, recording_header
from wmps_acq.service.runner import Service

#: Simulated seconds played: 12 heartbeats, so the fit's last ones span 10 s (drift fitted).
PLAYED_S = 12.5
#: Allowed t_unix - truth (s): late by the heartbeats' unseen delay, hardly early.
LATE_S, EARLY_S = 3e-3, 1e-3


def _scenario() -> Scenario:
    base = Scenario.load(SCENARIOS / "liu2013.toml")
    processors = [p.model_copy(update={"clock_drift_ppm": 40.0}) for p in base.processors]
    network = base.network.model_copy(update={"latency_s": 0.0})
    return base.model_copy(update={"processors": processors, "network": network})


async def test_live_poses_carry_the_host_wall_time_of_their_instant_and_replay_none(
    mosquitto: MosquittoBroker, tmp_path: Path
) -> None:
    scenario = _scenario()
    assert scenario.processors[0].clock_offset_s == 1234.5
    emulator = Emulator(scenario)
    port = free_udp_port()
    config = service_config(scenario, mosquitto, [{"kind": "udp", "bind": f"127.0.0.1:{port}"}])
    datagrams = list(emulator.datagrams(PLAYED_S))  # computed first: the sends keep time
    path = tmp_path / "live.wmpsrec"
    udp = transport_for(config.inputs[0])
    starts: list[float] = []

    def clock() -> float:
        """`send`'s clock; its first reading is the emulation's true time 0."""
        now = time.monotonic()
        if not starts:
            starts.append(now)
        return now

    async with (
        ArrivalRecorder(path, recording_header(config, [udp.name], command="test")) as recorder,
        Subscriber(mosquitto, ["wmps/objects/+/pose"], client_id="t-unix-sub") as sub,
        running(Service(config, transports=[RecordingTap(udp, recorder)])),
    ):
        sink = await UdpSink("127.0.0.1", port).open([p.id for p in scenario.processors])
        try:
            await send_datagrams(datagrams, [sink], clock=clock)
        finally:
            sink.close()
        poses = await poses_until(sub, emulator.truth.clock(1).seconds(PLAYED_S - 0.1))
    wall_minus_monotonic = time.time() - time.monotonic()
    truth = emulator.truth.clock(1)

    # the mapping comes with the MIN_SAMPLES-th heartbeat (at true time 4 s); a cycle
    # closes within the 0.2 s deadline of its end
    first_mapped = float(MIN_SAMPLES)
    stamped = [p for p in poses if "t_unix" in p]
    assert all(truth.true_time(p["t"]) < first_mapped + 0.01 for p in poses if "t_unix" not in p)
    assert all(truth.true_time(p["t"]) > first_mapped - 0.3 for p in stamped)
    late_poses = [p for p in stamped if truth.true_time(p["t"]) > PLAYED_S - 2.0]
    assert len(late_poses) > 20  # with the drift fitted
    errors = [
        p["t_unix"] - (starts[0] + truth.true_time(p["t"]) + wall_minus_monotonic) for p in stamped
    ]
    assert len(errors) > 100
    assert min(errors) > -EARLY_S
    assert max(errors) < LATE_S

    # replayed, the recorded host times are another run's monotonic clock: no t_unix
    jsonl = tmp_path / "replay.jsonl"
    with jsonl.open("wb") as file:
        summary = await Replay(config, path, JsonlSink(file), speed=0.0).run()
    replayed = [json.loads(line) for line in jsonl.read_text().splitlines()]
    assert summary.poses == len(replayed) >= len(poses)
    assert not any("t_unix" in p for p in replayed)
    assert [p["t"] for p in replayed[: len(poses)]] == [p["t"] for p in poses]
