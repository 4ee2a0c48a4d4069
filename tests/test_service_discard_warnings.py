"""Input the service throws away wholesale is said in the log, once per kind and id.

A processor id, transmitter ids or ``allow_sources`` typed wrong made the service discard
every sweep with only the start and stop lines in the journal (0 poses; the counters
nested in health). Now each unknown id, foreign source and HELLO tick rate mismatch is
one warning naming it and the key to check, a flood of distinct ids names the first
few and counts the rest, and an object whose poses stay away while its processors'
sweeps arrive is one warning too.
"""

from __future__ import annotations

import json
import logging
import tomllib
from dataclasses import replace
from typing import Any

import pytest

from drivers.virtual import VirtualTransport
from simulator.emulator import Emulator
from simulator.outputs import VirtualSink
from simulator.service_config import service_config_toml
from tests.broker import MosquittoBroker, Subscriber
from tests.service_harness import offline_pipeline, play, running
from tests.tracking_scenes import moves, scenario
from wmps_acq.assembler import AssemblerStats
from wmps_acq.config import ServiceConfig
from wmps_acq.engine.pose_engine import EngineStats
from wmps_acq.service import discard_warnings
from wmps_acq.service.discard_warnings import NAMED_PER_KIND, DiscardWarnings
from wmps_acq.service.runner import Service

SCENE = scenario(moves(0.0), 2.0)
PROCESSOR = SCENE.processors[0]
TICK_HZ = PROCESSOR.tick_hz


def _config(**edits: Any) -> ServiceConfig:
    """The scene's true configuration (its calibration, processors, an input), with
    ``edits`` replacing top-level tables."""
    data = tomllib.loads(
        service_config_toml(SCENE, [{"kind": "udp", "bind": "127.0.0.1:0"}], {"port": 1})
    )
    data.update(edits)
    return ServiceConfig.model_validate(data)


def _messages(
    warnings: DiscardWarnings,
    assembler: AssemblerStats,
    engine: EngineStats,
    inputs: dict[str, dict[str, Any]],
    sweeps: dict[int, int],
    now: float = 1.0,
) -> list[str]:
    """The messages of one check, without their levels."""
    return [m for _, m in warnings.check(assembler, engine, inputs, sweeps, now)]


def test_a_mistyped_processor_id_names_the_processor_sent() -> None:
    """Every receiver on processor 2, the cell's processor sends 1: one warning naming
    processor 1 and the configured 2, with the assembler's count; said once."""
    objects = [
        o.model_dump() | {"receivers": [r.model_dump() | {"processor": 2} for r in o.receivers]}
        for o in _config().objects
    ]
    config = _config(objects=objects, processors=[{"id": 2}])
    datagrams = list(Emulator(SCENE, seed=1).datagrams(0.5))
    sent = {d.processor_id for d in datagrams}
    assert sent == {PROCESSOR.id} == {1}
    pipeline, cycles, _ = offline_pipeline(config, datagrams)
    assert cycles == []
    stats = pipeline.assembler.stats
    warnings = DiscardWarnings(config, started=0.0)
    first = _messages(warnings, stats, EngineStats(), {}, {1: 1})
    assert first == [
        f"processor 1: its sweeps are discarded ({stats.unknown_receivers[1]} so far): no "
        "[[objects]] receiver or [[points]] entry is on processor 1 (they name processor(s) "
        "2): a mistyped `processor` id?"
    ]
    assert stats.unknown_receivers[1] >= 100
    assert _messages(warnings, stats, EngineStats(), {}, {1: 2}, now=2.0) == []


def test_a_channel_nobody_names_is_named_and_told_apart_from_an_unknown_processor() -> None:
    """The object's last receiver left out of the configuration (its processor sends it):
    the warning names that channel, not only the configured ones (it named none, and the
    engineer had to guess which of the processor's channels the configuration lacks)."""
    [obj] = _config().objects
    kept, [left_out] = obj.receivers[:-1], obj.receivers[-1:]
    config = _config(objects=[obj.model_dump() | {"receivers": [r.model_dump() for r in kept]}])
    pipeline, _, _ = offline_pipeline(config, list(Emulator(SCENE, seed=1).datagrams(0.5)))
    stats = pipeline.assembler.stats
    assert stats.unknown_channels == {left_out.processor: [left_out.channel]}
    [message] = _messages(DiscardWarnings(config, 0.0), stats, EngineStats(), {}, {})
    channels = ", ".join(str(c) for c in sorted(r.channel for r in kept))
    assert message == (
        f"processor {left_out.processor}: sweeps of channel(s) {left_out.channel}, which no "
        "[[objects]] receiver or [[points]] entry names, are discarded "
        f"({stats.unknown_receivers[left_out.processor]} so far; its configured channels: "
        f"{channels}): a receiver missing from the configuration, or a mistyped `channel`?"
    )


def test_a_flood_of_unknown_ids_names_the_first_few_and_counts_the_rest() -> None:
    """255 distinct transmitter ids (a corrupted stream): NAMED_PER_KIND lines, one that
    says the rest are counted, then nothing more however many arrive."""
    warnings = DiscardWarnings(_config(), 0.0)
    flood = AssemblerStats(unknown_transmitters=dict.fromkeys(range(3, 256), 1))
    messages = _messages(warnings, flood, EngineStats(), {}, {})
    assert len(messages) == NAMED_PER_KIND + 1
    assert [m.split(":")[0] for m in messages[:-1]] == [f"transmitter {t}" for t in range(3, 11)]
    assert "configured: 1, 2" in messages[0]
    assert messages[-1].startswith("sweeps of further transmitters not configured")
    more = AssemblerStats(unknown_transmitters=dict.fromkeys(range(256), 50))
    assert _messages(warnings, more, EngineStats(), {}, {}, now=2.0) == []


def test_datagrams_from_a_source_not_allowed_name_it_and_allow_sources() -> None:
    inputs = [{"kind": "udp", "bind": "127.0.0.1:5005", "allow_sources": ["10.0.0.2"]}]
    warnings = DiscardWarnings(_config(inputs=inputs), 0.0)
    stats: dict[str, dict[str, Any]] = {
        "udp:127.0.0.1:5005": {
            "foreign_datagrams": 30,
            "foreign_sources": {"10.0.0.21:40000": 30},
        }
    }
    [message] = _messages(warnings, AssemblerStats(), EngineStats(), stats, {})
    assert message == (
        "input udp:127.0.0.1:5005: datagrams from 10.0.0.21:40000 are discarded (30 so far): "
        "10.0.0.21 is not in allow_sources ['10.0.0.2']: a processor's address mistyped "
        "there?"
    )
    # the same processor from another source port (a restart) is not said again
    stats["udp:127.0.0.1:5005"]["foreign_sources"]["10.0.0.21:40001"] = 5
    assert _messages(warnings, AssemblerStats(), EngineStats(), stats, {}, now=2.0) == []


def test_no_pose_while_sweeps_arrive_is_said_once_and_its_end_too() -> None:
    config = _config()
    warnings = DiscardWarnings(config, started=0.0, no_pose_warn_s=10.0)
    engine = EngineStats(insufficient={"target": 40}, last_insufficient={"target": "x: y"})
    assert warnings.check(AssemblerStats(), EngineStats(), {}, {1: 100}, now=5.0) == []
    out = warnings.check(AssemblerStats(), engine, {}, {1: 300}, now=10.5)
    assert out == [(logging.WARNING, (
        "object target: no pose for 10 s while sweeps of its processor(s) 1 arrive (40 of "
        "its cycles were insufficient, the last: x: y)"
    ))]  # fmt: skip
    assert warnings.check(AssemblerStats(), engine, {}, {1: 500}, now=20.0) == []
    posed = replace(engine, solved={"target": 1})
    assert warnings.check(AssemblerStats(), posed, {}, {1: 600}, now=21.0) == [
        (logging.INFO, "object target: poses again after 21 s without")
    ]


def test_no_pose_again_after_its_processors_paused_is_warned_of_again() -> None:
    """Warned of, then its processors stop sending (switched off for a repair), then send
    again, still without a pose: a new stretch, warned of again (it was not: the first
    warning's flag outlived the pause); the first pose ends the whole silence."""
    warnings = DiscardWarnings(_config(), started=0.0, no_pose_warn_s=10.0)
    engine = EngineStats()
    assert warnings.check(AssemblerStats(), engine, {}, {1: 100}, now=5.0) == []
    [(level, first)] = warnings.check(AssemblerStats(), engine, {}, {1: 300}, now=10.5)
    assert level == logging.WARNING
    assert first.startswith("object target: no pose for 10 s")
    for now in (15.0, 20.0):  # paused: no sweeps
        assert warnings.check(AssemblerStats(), engine, {}, {1: 300}, now=now) == []
    assert warnings.check(AssemblerStats(), engine, {}, {1: 400}, now=25.0) == []
    [(level, again)] = warnings.check(AssemblerStats(), engine, {}, {1: 600}, now=31.0)
    assert level == logging.WARNING
    assert again.startswith("object target: no pose for 11 s")  # the stretch from 20 s
    assert warnings.check(AssemblerStats(), engine, {}, {1: 800}, now=45.0) == []
    posed = replace(engine, solved={"target": 1})
    assert warnings.check(AssemblerStats(), posed, {}, {1: 900}, now=50.0) == [
        (logging.INFO, "object target: poses again after 50 s without")
    ]


def test_no_pose_is_not_warned_of_while_its_processors_send_no_sweeps() -> None:
    """A processor switched off is not a discard: its own counters say so."""
    warnings = DiscardWarnings(_config(), started=0.0, no_pose_warn_s=1.0)
    for now in (1.0, 5.0, 30.0):
        assert warnings.check(AssemblerStats(), EngineStats(), {}, {1: 0}, now=now) == []


async def test_the_live_service_warns_of_mistyped_ids_and_tick_rate(
    mosquitto: MosquittoBroker, caplog: pytest.LogCaptureFixture, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Transmitters 1 and 2 configured as 11 and 12, the processor's tick rate as a
    tenth of what its HELLO announces: the journal names transmitters 1 and 2, both
    tick rates, and the object without poses, once each (health every 0.3 s)."""
    monkeypatch.setattr(discard_warnings, "NO_POSE_WARN_S", 0.6)
    data = _config().model_dump(mode="json")
    data["mqtt"] = {"host": mosquitto.host, "port": mosquitto.port, "health_interval_s": 0.3}
    data["solver"]["workers"] = 0
    assert [t["id"] for t in data["transmitters"]] == [t.id for t in SCENE.transmitters] == [1, 2]
    for tx in data["transmitters"]:
        tx["id"] += 10
    data["processors"] = [{"id": PROCESSOR.id, "tick_hz": TICK_HZ / 10.0}]
    config = ServiceConfig.model_validate(data)
    transport = VirtualTransport("discard-warnings")
    with caplog.at_level(logging.INFO, logger="wmps_acq.service"):
        async with (
            Subscriber(mosquitto, ["wmps/health"], client_id="discard-warnings") as sub,
            running(Service(config, transports=[transport])),
        ):
            await play(Emulator(SCENE), [VirtualSink("discard-warnings")], seconds=1.5)
            health: dict[str, Any] = {}
            while not health.get("assembler", {}).get("unknown_transmitters"):
                message = await sub.messages.get()
                assert isinstance(message.payload, bytes)
                health = json.loads(message.payload)
    assert health["poses_per_object"] == {}
    said = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    tx = [m for m in said if m.startswith("transmitter ")]
    assert [m.split(":")[0] for m in tx] == ["transmitter 1", "transmitter 2"], said
    assert all("entry has id" in m and "(configured: 11, 12)" in m for m in tx), tx
    ticks = [m for m in said if "HELLO announces" in m]
    assert ticks == [
        f"processor 1: its HELLO announces tick_hz {TICK_HZ:g}, but [[processors]] tick_hz "
        f"is {TICK_HZ / 10:g}, which is used: its times (the poses' t, the cycles' timing) "
        "are off by a factor 10 if the processor is right; correct tick_hz, or leave it "
        "out to take the HELLO's"
    ], said
    silent = [m for m in said if m.startswith("object target: no pose for")]
    assert len(silent) == 1, said
    assert "while sweeps of its processor(s) 1 arrive (no cycle of it reached" in silent[0]
    assert not [m for m in said if m.startswith(("processor 1: its sweeps", "input "))], said
