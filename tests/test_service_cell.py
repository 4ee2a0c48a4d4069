"""A whole production cell through the service: 4 transmitters, 4 processors, 64 receivers.

The emulator's occlusion cell (columns, a robot base and a wall between the
transmitters and the objects, reflections, packet faults, four processors
with their own clock offsets and drifts): the car body's receivers sit on two
processors, so its poses exist only if the assembler aligned their clocks;
the probes are published as points.
"""

from __future__ import annotations

import asyncio
import json
from typing import Any

import numpy as np

from simulator.emulator import Emulator
from simulator.outputs import UdpSink
from simulator.scenario import Scenario
from tests.broker import MosquittoBroker, Subscriber
from tests.service_harness import (
    SCENARIOS,
    free_udp_port,
    play,
    pose_errors,
    running,
    service_config,
)
from wmps_acq.payloads import PointPayload
from wmps_acq.service.runner import Service

PLAYED_S = 2.0
SIGMAS = 5.0


async def _collect(
    sub: Subscriber, t_end_s: float
) -> tuple[dict[str, list[dict[str, Any]]], list[PointPayload]]:
    """Poses by object and points, until a car body pose at or after ``t_end_s``."""
    poses: dict[str, list[dict[str, Any]]] = {}
    points: list[PointPayload] = []
    async with asyncio.timeout(30.0):
        while not poses.get("car_body") or poses["car_body"][-1]["t"] < t_end_s:
            message = await sub.messages.get()
            assert isinstance(message.payload, bytes)
            if "/points/" in str(message.topic):
                points.append(PointPayload.model_validate_json(message.payload))
            else:
                pose = json.loads(message.payload)
                poses.setdefault(pose["object"], []).append(pose)
    return poses, points


async def test_cell_with_four_processors_gives_poses_and_points_matching_truth(
    mosquitto: MosquittoBroker,
) -> None:
    scenario = Scenario.load(SCENARIOS / "cell-occlusion.toml")
    emulator = Emulator(scenario)
    truth = emulator.truth
    port = free_udp_port()
    # two solver processes: the objects and points are split between them, and the
    # poses, points and health counters must come back whole
    config = service_config(
        scenario, mosquitto, [{"kind": "udp", "bind": f"127.0.0.1:{port}"}], workers=2
    )
    service = Service(config)
    topics = ["wmps/objects/+/pose", "wmps/points/+"]
    async with (
        Subscriber(mosquitto, topics, client_id="cell-sub") as sub,
        running(service),
    ):
        sink = await UdpSink("127.0.0.1", port).open([p.id for p in scenario.processors])
        try:
            await play(emulator, [sink], PLAYED_S)
        finally:
            sink.close()
        # processor 1 is the car body's reference clock
        poses, points = await _collect(sub, t_end_s=truth.clock(1).seconds(PLAYED_S - 0.2))
    # the counters of both solver processes, merged: every object and point is in them
    solved = service.health().poses_per_object
    assert {n: solved[n] >= len(p) for n, p in poses.items()} == dict.fromkeys(poses, True)
    assert solved.keys() >= {"car_body", "robot_tool", "fixture", "probe1", "probe2"}
    sync = service.pipeline.assembler.stats.clock_sync["2->1"]
    assert sync.usable
    # processor 2 (+3.5 ppm) mapped onto processor 1 (-8 ppm): the scenario gives -11.5 ppm
    assert abs(sync.drift_ppm - (-8.0 - 3.5)) < 0.5
    assert len(poses["car_body"]) >= 20
    # the robot tool's receivers sit on processors 2 and 3: aligned clocks or no pose
    tool_processors = [{r.split(":")[0] for r in p["receivers"]} for p in poses["robot_tool"]]
    assert sum(used == {"2", "3"} for used in tool_processors) >= len(tool_processors) // 2
    for name, reference in (("car_body", 1), ("robot_tool", 2), ("fixture", 4)):
        assert len(poses[name]) >= 20, name
        for pose in poses[name]:
            R_true, T_true = truth.pose_at(name, truth.true_time(reference, pose["t"]))
            dpos, drot = pose_errors(pose, R_true, T_true)
            sigma_pos = float(np.linalg.norm(pose["std_position_mm"]))
            sigma_rot = float(np.linalg.norm(pose["std_rotation_deg"]))
            assert dpos <= SIGMAS * sigma_pos + 1e-3, (name, pose["source"], dpos, sigma_pos)
            assert drot <= SIGMAS * sigma_rot + 1e-5, (name, pose["source"], drot, sigma_rot)
    assert {p.name for p in points} >= {"probe1", "probe2"}
    unverifiable_misses = 0
    for point in points:
        processor = next(o for o in scenario.objects if o.name == point.name).receivers[0].processor
        t_true = truth.true_time(processor, point.t)
        x_true = truth.receivers_glob_mm(point.name, t_true)[0]
        error = np.abs(np.array(point.position_mm) - x_true)
        if np.all(error <= SIGMAS * np.array(point.std_mm) + 1e-3):
            continue
        # With exactly 3 planes a fix has no redundancy: a reflection (this scenario
        # has 0.2 % of them) cannot be told from a good crossing. With more, the
        # chi2 gate must have caught it.
        assert point.n_planes == 3, (point.name, point.n_planes, error)
        unverifiable_misses += 1
    assert unverifiable_misses <= 0.02 * len(points)
