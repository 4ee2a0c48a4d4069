"""WmpsClient argument checks and subscriptions (no broker needed)."""

from __future__ import annotations

import pytest

from wmps_acq.client import WmpsClient


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"persistent": True}, "fixed client_id"),
        ({"share_group": "a/b"}, "share_group"),
        ({"share_group": "+"}, "share_group"),
        ({"kinds": []}, "kinds"),
        ({"kinds": ["pose", "poses"]}, "kinds"),
        ({"queue_size": 0}, "queue_size"),
        ({"topic_prefix": "cell/+"}, "wildcards"),
        ({"topic_prefix": "cell/"}, "start or end with /"),
        # Names that would make a filter paho rejects (retried for ever) or that
        # matches other topics than the object's.
        ({"objects": ["a+b"]}, "object names"),
        ({"objects": ["target", "#"]}, "object names"),
        ({"objects": ["arm/tool"]}, "object names"),
        ({"objects": ["+"]}, "object names"),
        ({"objects": "target"}, "list of object names"),  # would be objects t, a, r, ...
        ({"objects": [], "kinds": ["pose"]}, "subscribes to nothing"),
        # Out of MQTT's ranges: paho refused every connection attempt (a traceback per
        # retry, for ever), and a port above 65535 silently wrapped to another one.
        ({"port": 0}, "port must be an integer in 1..65535"),
        ({"port": -1}, "port"),
        ({"port": 1883 + 65536}, "port"),
        ({"keepalive_s": -1}, "keepalive_s"),
        ({"keepalive_s": 70000}, "keepalive_s"),
        ({"client_id": "x1", "persistent": True, "session_expiry_s": 2**32}, "session_expiry_s"),
        ({"session_expiry_s": -1}, "session_expiry_s"),
    ],
)
def test_bad_arguments_are_refused_with_a_reason(kwargs: dict[str, object], message: str) -> None:
    with pytest.raises(ValueError, match=message):
        WmpsClient("127.0.0.1", **kwargs)  # type: ignore[arg-type]


def test_subscriptions_follow_kinds_objects_and_share_group() -> None:
    client = WmpsClient("127.0.0.1", topic_prefix="plant/c1", objects=["a", "b"], share_group="g")
    assert client.subscriptions() == [
        "$share/g/plant/c1/objects/a/pose",
        "$share/g/plant/c1/objects/b/pose",
        "$share/g/plant/c1/points/+",
        "plant/c1/status",
        "plant/c1/health",
    ]
    assert not client.decoder.tracker.track_gaps  # a member sees only a share of each stream
    only_status = WmpsClient("127.0.0.1", kinds=["status"])
    assert only_status.subscriptions() == ["wmps/status"]
    assert only_status.decoder.tracker.track_gaps


async def test_iterating_outside_async_with_is_an_error() -> None:
    client = WmpsClient("127.0.0.1")
    with pytest.raises(RuntimeError, match="async with"):
        await anext(client.poses())
