"""A broker that refuses the publisher, on a real mosquitto: the refusal is seen, and why.

A connection reset before the CONNACK (plain MQTT to a TLS listener, a client
certificate the broker rejects) fails the attempt at once and names the socket's
error, instead of sitting out the CONNACK wait (`ACK_TIMEOUT_S`) per attempt and
reporting "Operation timed out". An ACL that refuses the service's publishes
(acknowledged all the same in MQTT 3.1.1) is noticed by the service's own retained
status not coming back to it: one warning, and ``mqtt.own_status_echoed`` false.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import shutil
import subprocess
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import aiomqtt
import pytest

from tests.broker import MosquittoBroker
from tests.pki import make_pki, tls_listener
from tests.test_publish_mqtt import STOP_S, WAIT_S, pose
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
    extra = "\n".join(tls_listener(pki, tls_port))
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


# ------------------------------------------------ an ACL that refuses the service's topics
#
# MQTT 3.1.1 has no negative PUBACK: mosquitto acknowledges a QoS 1 publish its ACL
# refuses and drops the message. The service must notice by its own retained status
# not coming back to it, and say so: once, in the log, and in health.

PUBLISHER, DASHBOARD, PASSWORD = "wmps-acq", "dash", "pw"
PREFIX = "plant/cell7"

#: The shipped deploy/mosquitto/wmps-acq.acl's rule (the service writes under wmps/ only)
#: with a dashboard that reads everything: a service under PREFIX is refused.
ACL_WRITE_REFUSED = f"user {PUBLISHER}\ntopic readwrite wmps/#\nuser {DASHBOARD}\ntopic read #\n"
#: The service may write under PREFIX but not read it; the dashboard reads it.
ACL_READ_REFUSED = f"user {PUBLISHER}\ntopic write {PREFIX}/#\nuser {DASHBOARD}\ntopic read #\n"
ACL_ALLOWED = f"user {PUBLISHER}\ntopic readwrite {PREFIX}/#\nuser {DASHBOARD}\ntopic read #\n"

#: The publisher's echo deadline is its ack timeout, min(keepalive_s, ACK_TIMEOUT_S): 1 s.
KEEPALIVE_S = 1


@dataclass
class AclBroker:
    broker: MosquittoBroker
    acl: Path


@pytest.fixture
def acl_broker(tmp_path: Path, request: pytest.FixtureRequest) -> Any:
    if find_mosquitto() is None or shutil.which("mosquitto_passwd") is None:
        pytest.skip("needs mosquitto and mosquitto_passwd")
    tmp_path.joinpath("auth").mkdir()
    passwd, acl = tmp_path / "auth" / "passwd", tmp_path / "auth" / "acl"
    for user in (PUBLISHER, DASHBOARD):
        subprocess.run(["mosquitto_passwd", "-b", *(["-c"] if user == PUBLISHER else []),
                        str(passwd), user, PASSWORD], check=True, capture_output=True,
                       timeout=30)  # fmt: skip
    acl.write_text(request.param, encoding="utf-8")
    broker = MosquittoBroker(tmp_path / "mosquitto",
                             extra_config=f"password_file {passwd}\nacl_file {acl}")  # fmt: skip
    broker.start()
    try:
        yield AclBroker(broker, acl)
    finally:
        broker.kill()


class LogLines(logging.Handler):
    """The publisher's log lines holding `needle`, and an event set by the first."""

    def __init__(self, needle: str) -> None:
        super().__init__(logging.DEBUG)
        self.needle = needle
        self.lines: list[str] = []
        self.seen = asyncio.Event()  # emitted on the event loop: the publisher's own task

    def emit(self, record: logging.LogRecord) -> None:
        if self.needle in (message := record.getMessage()):
            self.lines.append(message)
            self.seen.set()


@contextlib.contextmanager
def log_lines(needle: str) -> Iterator[LogLines]:
    lines = LogLines(needle)
    logger = logging.getLogger("wmps_acq.publish.mqtt")
    level = logger.level
    logger.setLevel(logging.DEBUG)
    logger.addHandler(lines)
    try:
        yield lines
    finally:
        logger.removeHandler(lines)
        logger.setLevel(level)


def acl_config(ab: AclBroker) -> MqttConfig:
    return MqttConfig(host=ab.broker.host, port=ab.broker.port, topic_prefix=PREFIX, qos=1,
                      username=PUBLISHER, password=PASSWORD, keepalive_s=KEEPALIVE_S,
                      reconnect_min_s=0.05, reconnect_max_s=0.25)  # fmt: skip


def dashboard(ab: AclBroker) -> aiomqtt.Client:
    return aiomqtt.Client(ab.broker.host, ab.broker.port, username=DASHBOARD, password=PASSWORD)


async def next_message(client: aiomqtt.Client) -> aiomqtt.Message:
    async with asyncio.timeout(WAIT_S):
        return await anext(aiter(client.messages))


def assert_names_both_causes(warning: str) -> None:
    assert f"{PREFIX}/status" in warning
    assert f"refuses client 'wmps-acq-plant-cell7' (user {PUBLISHER!r}) publishing" in warning
    assert "or refuses it reading them" in warning


@pytest.mark.parametrize("acl_broker", [ACL_WRITE_REFUSED], indirect=True, ids=["write_refused"])
async def test_publishes_the_acl_refuses_are_noticed_by_the_missing_status_echo(
    acl_broker: AclBroker,
) -> None:
    pub = MqttPublisher(acl_config(acl_broker), new_run_id())
    async with dashboard(acl_broker) as dash:
        await dash.subscribe("#", qos=1)
        with log_lines("did not echo") as warnings:
            pub.start()
            try:
                pub.publish_pose(pose(pub.run_id, 0))
                async with asyncio.timeout(WAIT_S):
                    await pub.outbox.wait_empty()  # the broker acknowledged it
                    await warnings.seen.wait()
                stats = pub.stats()
            finally:
                await pub.stop(STOP_S)
        # Truth from the broker: a message published after the pose's PUBACK, on a topic
        # the service may write, is the first the dashboard gets (mosquitto handles one
        # client's packets in order and refused the pose before acknowledging it).
        async with aiomqtt.Client(acl_broker.broker.host, acl_broker.broker.port,
                                  username=PUBLISHER, password=PASSWORD) as other:  # fmt: skip
            await other.publish("wmps/sentinel", b"after", qos=1)
        first = await next_message(dash)
    assert str(first.topic) == "wmps/sentinel", f"the dashboard got {first.topic} first"
    assert stats.published == 1  # acknowledged, so counted: but it never reached anyone
    assert stats.publish_errors == 0
    assert stats.own_status_echoed is False
    (warning,) = warnings.lines  # one, named
    assert_names_both_causes(warning)


@pytest.mark.parametrize("acl_broker", [ACL_READ_REFUSED], indirect=True, ids=["read_refused"])
async def test_a_service_that_may_not_read_its_status_warns_but_its_poses_arrive(
    acl_broker: AclBroker,
) -> None:
    pub = MqttPublisher(acl_config(acl_broker), new_run_id())
    async with dashboard(acl_broker) as dash:
        await dash.subscribe(f"{PREFIX}/#", qos=1)
        with log_lines("did not echo") as warnings:
            pub.start()
            try:
                pub.publish_pose(pose(pub.run_id, 0))
                async with asyncio.timeout(WAIT_S):
                    await warnings.seen.wait()
                topics = [str((await next_message(dash)).topic) for _ in range(2)]
                stats = pub.stats()
            finally:
                await pub.stop(STOP_S)
    assert topics == [f"{PREFIX}/status", f"{PREFIX}/objects/target/pose"]  # delivered
    assert stats.own_status_echoed is False
    (warning,) = warnings.lines
    assert_names_both_causes(warning)


@pytest.mark.parametrize("acl_broker", [ACL_ALLOWED], indirect=True, ids=["allowed"])
async def test_an_acl_that_allows_the_prefix_echoes_the_status_and_warns_of_nothing(
    acl_broker: AclBroker,
) -> None:
    pub = MqttPublisher(acl_config(acl_broker), new_run_id())
    with log_lines("did not echo") as warnings, log_lines("echoed by the broker") as echoed:
        pub.start()
        try:
            async with asyncio.timeout(WAIT_S):
                await echoed.seen.wait()  # then this connection's check has nothing to say
            stats = pub.stats()
        finally:
            await pub.stop(STOP_S)
    assert stats.own_status_echoed is True
    assert warnings.lines == []


@pytest.mark.parametrize("acl_broker", [ACL_WRITE_REFUSED], indirect=True, ids=["write_refused"])
async def test_the_status_echo_clears_the_warning_state_once_the_acl_allows_it(
    acl_broker: AclBroker,
) -> None:
    pub = MqttPublisher(acl_config(acl_broker), new_run_id())
    with log_lines("did not echo") as warnings, log_lines("echoed by the broker now") as echoed:
        pub.start()
        try:
            async with asyncio.timeout(WAIT_S):
                await warnings.seen.wait()
            refused = pub.stats().own_status_echoed
            acl_broker.acl.write_text(ACL_ALLOWED, encoding="utf-8")  # the operator's fix
            acl_broker.broker.stop()
            await acl_broker.broker.start_async()
            async with asyncio.timeout(WAIT_S):
                await echoed.seen.wait()  # on the publisher's next connection
            stats = pub.stats()
        finally:
            await pub.stop(STOP_S)
    assert refused is False
    assert stats.own_status_echoed is True
    assert stats.reconnects == 1
    assert len(warnings.lines) == 1
