"""TLS (server verification, client certificate) and username/password, on a real mosquitto.

The broker gets a second listener with TLS, a required client certificate and
a password file; certificates come from openssl at test time (EC keys: fast).
The subscriber watches through the plain listener.
"""

from __future__ import annotations

import asyncio
import gc
import shutil
import subprocess
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

from tests.broker import MosquittoBroker, Subscriber
from tests.pki import make_pki, tls_listener
from tests.test_publish_mqtt import STOP_S, WAIT_S, status_of
from wmps_acq.config import MqttConfig
from wmps_acq.demo.broker import find_mosquitto, free_tcp_port
from wmps_acq.payloads import new_run_id
from wmps_acq.publish import MqttPublisher, Topics

#: The only name in the server certificate: connecting to 127.0.0.1 mismatches it.
SERVER_NAME = "broker.test"
USER, PASSWORD = "wmps", "s3cret pass"

#: How long a refused publisher is watched for a (wrong) connection (s).
REFUSED_WATCH_S = 1.0


@dataclass(frozen=True)
class TlsBroker:
    broker: MosquittoBroker
    tls_port: int
    ca: Path
    client_cert: Path
    client_key: Path


@pytest.fixture
def tls_broker(tmp_path: Path) -> Any:
    if find_mosquitto() is None or shutil.which("openssl") is None:
        pytest.skip("needs mosquitto and openssl")
    if shutil.which("mosquitto_passwd") is None:
        pytest.skip("needs mosquitto_passwd")
    pki = make_pki(tmp_path / "pki", SERVER_NAME)
    passwd = pki / "passwd"
    subprocess.run(["mosquitto_passwd", "-b", "-c", str(passwd), USER, PASSWORD], check=True,
                   capture_output=True, timeout=30)  # fmt: skip
    tls_port = free_tcp_port()
    extra = "\n".join([f"password_file {passwd}", *tls_listener(pki, tls_port)])
    broker = MosquittoBroker(tmp_path / "mosquitto", extra_config=extra)
    broker.start()
    try:
        yield TlsBroker(broker, tls_port, pki / "ca.crt", pki / "client.crt", pki / "client.key")
    finally:
        broker.kill()


def tls_config(tb: TlsBroker, prefix: str, **overrides: Any) -> MqttConfig:
    fields: dict[str, Any] = {
        "host": "127.0.0.1",
        "port": tb.tls_port,
        "topic_prefix": prefix,
        "tls": True,
        "ca_file": str(tb.ca),
        "certfile": str(tb.client_cert),
        "keyfile": str(tb.client_key),
        "tls_insecure": True,  # the certificate names broker.test, we dial 127.0.0.1
        "username": USER,
        "password": PASSWORD,
        "reconnect_min_s": 0.05,
        "reconnect_max_s": 0.2,
    }
    fields.update(overrides)
    return MqttConfig(**fields)


async def test_publisher_connects_with_tls_client_certificate_and_password(
    tls_broker: TlsBroker,
) -> None:
    topics = Topics("test/tls")
    async with Subscriber(tls_broker.broker, [topics.status], client_id="tls-sub") as sub:
        pub = MqttPublisher(tls_config(tls_broker, topics.prefix), new_run_id())
        pub.start()
        status = status_of(await sub.get(WAIT_S))
        await pub.stop(STOP_S)
    assert (status.state, status.run_id) == ("online", pub.run_id)
    assert pub.stats().publish_errors == 0


@pytest.mark.parametrize(
    ("overrides", "why"),
    [
        ({"password": "wrong"}, "wrong password"),
        ({"tls_insecure": False}, "certificate names another host"),
        ({"ca_file": None}, "server certificate not from a trusted CA"),
    ],
)
async def test_publisher_refused_keeps_retrying_and_never_connects(
    tls_broker: TlsBroker, overrides: dict[str, Any], why: str
) -> None:
    pub = MqttPublisher(tls_config(tls_broker, "test/refused", **overrides), new_run_id())
    pub.start()
    with pytest.raises(TimeoutError):  # an absence can only be watched for a while
        await asyncio.wait_for(pub.wait_connected(), REFUSED_WATCH_S)
    await pub.stop(STOP_S)
    gc.collect()  # a socket of a failed handshake left unclosed would warn (= fail) here
    assert pub.stats().publish_errors >= 2, why  # it retried
    assert pub.stats().reconnects == 0
