"""The live service warns when its fits' variance factor says the configuration
understates the noise: once per object, in the log, with the factor in health."""

from __future__ import annotations

import json
import logging
from typing import Any

import pytest

from drivers.virtual import VirtualTransport
from simulator.emulator import Emulator
from simulator.outputs import VirtualSink
from tests.broker import MosquittoBroker, Subscriber
from tests.service_harness import play, running, service_config
from tests.tracking_scenes import moves, scenario
from wmps_acq.service.health import VARIANCE_FACTOR_WARN
from wmps_acq.service.runner import Service

PLAYED_S = 2.0


async def _health_with_factor(sub: Subscriber, reports: int) -> list[dict[str, Any]]:
    """Health reports until ``reports`` of them carry the target's variance factor."""
    out: list[dict[str, Any]] = []
    while len(out) < reports:
        message = await sub.messages.get()
        assert isinstance(message.payload, bytes)
        health: dict[str, Any] = json.loads(message.payload)
        if "target" in health["engine"].get("variance_factor", {}):
            out.append(health)
    return out


async def test_an_understated_sigma_is_warned_of_once(
    mosquitto: MosquittoBroker, caplog: pytest.LogCaptureFixture
) -> None:
    """The emulator's 2 arcsec configured as 1: every fit still passes its own test, the
    factor is ~4. (Still target, tracking off: with sigma understated the tracker would
    take it for moving, and only static fits count.)"""
    still = scenario(moves(0.0), PLAYED_S + 1.0)
    config = service_config(
        still, mosquitto, [{"kind": "udp", "bind": "127.0.0.1:0"}], workers=0,
        mqtt={"host": mosquitto.host, "port": mosquitto.port, "qos": 1,
              "health_interval_s": 0.3},
        tracking={"enabled": False},
    )  # fmt: skip
    assert config.solver.sigma_theta_arcsec == still.noise.angle_sigma_arcsec == 2.0
    config = config.model_copy(
        update={"solver": config.solver.model_copy(update={"sigma_theta_arcsec": 1.0})}
    )
    transport = VirtualTransport("fit-warning")
    with caplog.at_level(logging.WARNING, logger="wmps_acq.service"):
        async with (
            Subscriber(mosquitto, ["wmps/health"], client_id="fit-warning") as sub,
            running(Service(config, transports=[transport])),
        ):
            await play(Emulator(still), [VirtualSink("fit-warning")], seconds=PLAYED_S)
            reports = await _health_with_factor(sub, 3)
    factors = [h["engine"]["variance_factor"]["target"] for h in reports]
    assert all(3.0 < f < 5.5 for f in factors), factors
    assert all(h["insufficient_cycles_per_object"].get("target", 0) == 0 for h in reports)
    warnings = [r.getMessage() for r in caplog.records if "variance factor" in r.getMessage()]
    assert len(warnings) == 1, warnings
    assert warnings[0].startswith("object target: its static fits' variance factor is ")
    assert float(warnings[0].split("factor is ")[1].split()[0]) > VARIANCE_FACTOR_WARN
