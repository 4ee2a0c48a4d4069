"""Every visibility pattern of the measurement core, end to end, with the method named.

The emulator plays the seed paper's setup (static target, both transmitters in
view); `VisibilityMask` hides fans from receivers as an obstacle would, and the
poses the service publishes over MQTT are checked against the ground truth.
Channels 1..6 are the paper's receivers 1..6; transmitters 1 and 2.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest

from simulator.emulator import Emulator
from simulator.outputs import UdpSink
from simulator.scenario import Scenario
from tests.broker import MosquittoBroker, Subscriber
from tests.service_harness import (
    SCENARIOS,
    HideRule,
    VisibilityMask,
    free_udp_port,
    play,
    pose_errors,
    poses_until,
    running,
    service_config,
)
from wmps_acq.service.runner import Service

PLAYED_S = 0.9
#: Patterns that start part-way (after a prior exists) begin here (host s).
LATE_START_S = 0.45
SIGMAS = 5.0


@dataclass(frozen=True)
class Pattern:
    hide: HideRule
    method: str  # the configured [solver] method
    named: str  # the method the poses must name
    planes: tuple[int, int]  # n_planes range [lo, hi] while the pattern holds
    receivers: tuple[int, ...]  # channels used
    start_s: float = 0.0
    also_named: tuple[str, ...] = ()  # what some of its poses may name instead


ALL = (1, 2, 3, 4, 5, 6)


def _hidden_from(table: dict[int, set[tuple[int, int]]], start_s: float = 0.0) -> HideRule:
    """Hide (transmitter, plane) pairs listed per channel, from ``start_s`` on."""

    def hide(t: float, channel: int, tx: int, plane: int) -> bool:
        return t >= start_s and (tx, plane) in table.get(channel, set())

    return hide


BOTH = {(1, 1), (1, 2)}
T1 = {(1, 1), (1, 2)}
T2 = {(2, 1), (2, 2)}
EVERYTHING = T1 | T2
PAPER_OCCLUSION = {1: T2, 3: T2, 5: T2, 2: T1, 4: T1, 6: T1}
ONLY_135_BY_T1 = {1: T2, 3: T2, 5: T2, 2: EVERYTHING, 4: EVERYTHING, 6: EVERYTHING}

PATTERNS = {
    # every receiver by both transmitters
    "both-auto": Pattern(_hidden_from({}), "auto", "all_planes", (24, 36), ALL),
    "both-conventional": Pattern(_hidden_from({}), "conventional", "conventional", (24, 36), ALL),
    # the paper's occlusion case: 1, 3, 5 by transmitter 1 and 2, 4, 6 by transmitter 2
    "paper-occlusion-auto": Pattern(
        _hidden_from(PAPER_OCCLUSION), "auto", "all_planes", (12, 18), ALL
    ),
    "paper-occlusion-six-point": Pattern(
        _hidden_from(PAPER_OCCLUSION), "six_point", "six_point", (12, 18), ALL
    ),
    # all six by transmitter 1 only (Eq. 9 nearly singular: only ours applies)
    "one-transmitter": Pattern(
        _hidden_from(dict.fromkeys(ALL, T2)), "auto", "all_planes", (12, 12), ALL
    ),
    # four receivers, each by one transmitter (only ours applies). A crossing of its 8
    # planes has redundancy 0.012: robust mode (the default) will not stand by a static
    # fit no test could expose a reflection on (tests/test_solvers_redundancy.py), so
    # the poses are the track's, its prediction checking every crossing; a cycle that
    # holds a transmitter's two revolutions checks itself.
    "four-receivers": Pattern(
        _hidden_from({1: T2, 2: T2, 3: T1, 4: T1, 5: EVERYTHING, 6: EVERYTHING}),
        "auto",
        "track",
        (8, 12),
        (1, 2, 3, 4),
        also_named=("all_planes",),
    ),
    # single fans only: plane 1 of transmitter 1 and plane 2 of transmitter 2
    "single-fans": Pattern(
        _hidden_from({key: {(1, 2), (2, 1)} for key in ALL}), "auto", "all_planes", (12, 18), ALL
    ),
    # receivers 1, 3, 5 each by one transmitter, with a prior from before the occlusion:
    # 6 planes for 6 unknowns, none checked by another, so the track's (as above)
    "three-receivers-prior-auto": Pattern(
        _hidden_from(ONLY_135_BY_T1, LATE_START_S),
        "auto",
        "track",
        (6, 6),
        (1, 3, 5),
        LATE_START_S,
    ),
    "three-receivers-prior-three-point": Pattern(
        _hidden_from(ONLY_135_BY_T1, LATE_START_S),
        "three_point",
        "three_point",
        (6, 6),
        (1, 3, 5),
        LATE_START_S,
    ),
}


@pytest.mark.parametrize("name", list(PATTERNS))
async def test_visibility_pattern_end_to_end(mosquitto: MosquittoBroker, name: str) -> None:
    pattern = PATTERNS[name]
    scenario = Scenario.load(SCENARIOS / "liu2013.toml")
    emulator = Emulator(scenario)
    port = free_udp_port()
    config = service_config(
        scenario, mosquitto, [{"kind": "udp", "bind": f"127.0.0.1:{port}"}], method=pattern.method
    )
    clock = emulator.truth.clock(1)
    async with (
        Subscriber(mosquitto, ["wmps/objects/+/pose"], client_id=f"pattern-{name}") as sub,
        running(Service(config)),
    ):
        sink = await UdpSink("127.0.0.1", port).open([p.id for p in scenario.processors])
        try:
            await play(emulator, [VisibilityMask(sink, pattern.hide)], PLAYED_S)
        finally:
            sink.close()
        poses = await poses_until(sub, clock.seconds(PLAYED_S - 0.1))
    held = [p for p in poses if clock.true_time(p["t"]) > pattern.start_s + 0.08]
    # a pose for (nearly) every 30 Hz cycle while the pattern held
    cycles = (PLAYED_S - 0.1 - pattern.start_s - 0.08) * 30.0
    assert len(held) >= 0.8 * cycles, f"{len(held)} poses in ~{cycles:.0f} cycles"
    lo, hi = pattern.planes
    # Nearly every pose uses the pattern's planes; one may have fewer when the
    # tracker's gate set crossings aside or a cycle closed at its deadline on a
    # loaded machine (both correct behaviour), never fewer than a pose needs.
    wanted = [f"1:{c}" for c in pattern.receivers]
    full = [lo <= p["n_planes"] <= hi and sorted(p["receivers"]) == wanted for p in held]
    assert sum(full) >= 0.9 * len(held), [p["n_planes"] for p in held]
    for pose in held:
        assert pose["method"] in (pattern.named, *pattern.also_named)
        assert 6 <= pose["n_planes"] <= hi
        assert set(pose["receivers"]) <= set(wanted)
        # the pose says which transmitter each receiver was seen by: never a hidden one
        per_receiver = pose["planes_per_receiver"]
        assert sum(n for per_tx in per_receiver.values() for n in per_tx.values()) == (
            pose["n_planes"]
        )
        for receiver, per_tx in per_receiver.items():
            channel = int(receiver.split(":")[1])
            for tx in per_tx:
                fans = [p for p in (1, 2) if not pattern.hide(PLAYED_S, channel, int(tx), p)]
                assert fans, (name, receiver, tx)
        R_true, T_true = emulator.truth.pose_at("target", clock.true_time(pose["t"]))
        dpos, drot = pose_errors(pose, R_true, T_true)
        assert dpos <= SIGMAS * float(np.linalg.norm(pose["std_position_mm"])) + 1e-3
        assert drot <= SIGMAS * float(np.linalg.norm(pose["std_rotation_deg"])) + 1e-5
