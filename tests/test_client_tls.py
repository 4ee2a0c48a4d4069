"""WmpsClient over TLS with a client certificate and a password, on a real mosquitto.

The broker fixture (TLS listener, required client certificate, password file)
is the publisher's; the TLS context comes from the same [mqtt] settings the
monitor reads (`wmps_acq.publish.tls_context`).
"""

from __future__ import annotations

from tests.test_client_broker import PREFIX, connected, poses, publish, take
from tests.test_publish_tls import USER, TlsBroker, tls_broker, tls_config
from wmps_acq.client import WmpsClient
from wmps_acq.publish import tls_context

__all__ = ["tls_broker"]  # the fixture, used by name


async def test_client_receives_poses_over_tls_with_certificate_and_password(
    tls_broker: TlsBroker,
) -> None:
    config = tls_config(tls_broker, PREFIX)
    assert config.password is not None
    client = WmpsClient(
        config.host,
        config.port,
        topic_prefix=PREFIX,
        username=USER,
        password=config.password.get_secret_value(),
        tls=tls_context(config),
        kinds=["pose"],
    )
    async with client:
        await connected(client)
        await publish(tls_broker.broker, poses("run-a", [0, 1]))  # through the plain listener
        got = await take(client.poses(), 2)
    assert [p.seq for p in got] == [0, 1]
    assert client.stats.connection_errors == 0
