"""A broker that refuses the publisher, on a real mosquitto: the refusal is seen, and why.

A connection reset before the CONNACK (plain MQTT to a TLS listener, a client
certificate the broker rejects) fails the attempt at once and names the socket's
error, instead of sitting out the CONNACK wait (`ACK_TIMEOUT_S`) per attempt and
reporting "Operation timed out".
"""

from __future__ import annotations

import asyncio
import logging
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

from tests.broker import MosquittoBroker
from tests.pki import make_pki
from tests.test_publish_mqtt import STOP_S
from wmps_acq.config import MqttConfig
from wmps_acq.demo.broker import find_mosquitto, free_tcp_port
from wmps_acq.payloads import new_run_id
from wmps_acq.publish import MqttPublisher
from wmps_acq.publish.connection import ACK_TIMEOUT_S

#: Failed attempts that must fit in one CONNACK wait: with a 0.05-0.2 s backoff they take
#: well under a second when a reset fails the attempt at once, ACK_TIMEOUT_S each when not.
ATTEMPTS = 3

#: Pause between two looks at the publisher's counters (s): a poll interval, not a wait.
POLL_S = 0.01


@dataclass(frozen=True)
class TlsOnly:
    """A broker whose `tls_port` takes TLS only, and a client certificate of another CA."""

    broker: MosquittoBroker
    tls_port: int
    ca: Path
    foreign_cert: Path
    foreign_key: Path


@pytest.fixture
def tls_only(tmp_path: Path) -> Any:
    if find_mosquitto() is None or shutil.which("openssl") is None:
        pytest.skip("needs mosquitto and openssl")
    pki = make_pki(tmp_path / "pki", "localhost")
    foreign = make_pki(tmp_path / "foreign", "localhost")  # a CA the broker does not trust
    tls_port = free_tcp_port()
    extra = "\n".join([
        f"listener {tls_port} 127.0.0.1",
        f"cafile {pki / 'ca.crt'}",
        f"certfile {pki / 'server.crt'}",
        f"keyfile {pki / 'server.key'}",
        "require_certificate true",
    ])  # fmt: skip
    broker = MosquittoBroker(tmp_path / "mosquitto", extra_config=extra)
    broker.start()
    try:
        yield TlsOnly(broker, tls_port, pki / "ca.crt", foreign / "client.crt",
                      foreign / "client.key")  # fmt: skip
    finally:
        broker.kill()


def _failures(caplog: pytest.LogCaptureFixture) -> list[str]:
    return [
        r.getMessage()
        for r in caplog.records
        if r.name == "wmps_acq.publish.mqtt" and "lost or refused" in r.getMessage()
    ]


@pytest.mark.parametrize(
    ("tls", "cause"),
    [
        (False, "Connection reset by peer"),  # plain MQTT to the TLS listener
        (True, "TLSV1_ALERT"),  # a client certificate the broker does not trust
    ],
    ids=["plain_to_tls", "foreign_client_cert"],
)
async def test_attempt_reset_before_connack_fails_at_once_with_its_cause(
    tls_only: TlsOnly, caplog: pytest.LogCaptureFixture, tls: bool, cause: str
) -> None:
    fields: dict[str, Any] = {
        "host": "localhost",
        "port": tls_only.tls_port,
        "topic_prefix": "test/refused",
        "reconnect_min_s": 0.05,
        "reconnect_max_s": 0.2,
        "keepalive_s": 30,  # the CONNACK wait is ACK_TIMEOUT_S, not shorter
    }
    if tls:
        fields |= {"tls": True, "ca_file": str(tls_only.ca),
                   "certfile": str(tls_only.foreign_cert),
                   "keyfile": str(tls_only.foreign_key)}  # fmt: skip
    caplog.set_level(logging.INFO, logger="wmps_acq.publish")
    pub = MqttPublisher(MqttConfig(**fields), new_run_id())
    pub.start()
    try:
        async with asyncio.timeout(ACK_TIMEOUT_S):  # the old code's first failure came then
            # a poll: the publisher has no event per failed attempt, only the counter
            while pub.stats().publish_errors < ATTEMPTS:  # noqa: ASYNC110
                await asyncio.sleep(POLL_S)
    finally:
        await pub.stop(STOP_S)
    assert pub.stats().reconnects == 0
    (summary,) = _failures(caplog)  # the outage is logged once
    assert "before its CONNACK" in summary
    assert cause in summary
    assert "timed out" not in summary
