"""Whether a service is online under a topic prefix: its retained status, read once.

A replay publishes as `run` does, so onto a prefix where a service runs it would
mix its poses into the live streams and, at its end, leave its own retained
``offline`` on the status topic while the service still runs (and with the
service's client id it knocked the service off the broker). The replay asks this
first: the broker hands a subscriber the retained status right after the
subscription, so a short wait for it is enough; no status, or an ``offline``
one, means no service.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging

import aiomqtt
from pydantic import ValidationError

from wmps_acq.config import MqttConfig
from wmps_acq.payloads import StatusPayload
from wmps_acq.publish.connection import make_client, tls_context
from wmps_acq.publish.topics import Topics

log = logging.getLogger(__name__)

#: How long the retained status may take to arrive after the subscription (s): the broker
#: sends it at once; this only covers a slow network.
RETAINED_WAIT_S = 1.0


async def online_service(config: MqttConfig) -> StatusPayload | None:
    """The retained ``online`` status of a service under ``config``'s prefix, or None (no
    status, ``offline``, not a status payload, or the broker cannot be reached now)."""
    client = make_client(config, None, tls_context(config), 1, persistent=False)
    try:
        async with client:
            await client.subscribe(Topics(config.topic_prefix).status, qos=1)
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(RETAINED_WAIT_S):
                    async for message in client.messages:
                        return _online(message.payload)
    except aiomqtt.MqttError as exc:
        log.info("could not read %s's status (%s): taken as no service", config.host, exc)
    return None


def _online(payload: object) -> StatusPayload | None:
    if not isinstance(payload, bytes | bytearray):
        return None
    try:
        status = StatusPayload.model_validate_json(payload)
    except ValidationError:
        return None
    return status if status.state == "online" else None
