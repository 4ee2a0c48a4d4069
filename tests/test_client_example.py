"""examples/subscribe_poses.py against a real mosquitto: it prints typed poses and stops."""

from __future__ import annotations

import asyncio
import re
from pathlib import Path

from tests.broker import MosquittoBroker
from tests.test_client_broker import PREFIX, crafted_pose
from tests.test_monitor_broker import publish_until_done, run_process

EXAMPLE = Path(__file__).resolve().parent.parent / "examples" / "subscribe_poses.py"


async def test_example_prints_the_published_poses(mosquitto: MosquittoBroker) -> None:
    example = asyncio.create_task(
        run_process(
            str(EXAMPLE),
            *("--host", mosquitto.host, "--port", str(mosquitto.port)),
            *("--topic-prefix", PREFIX, "--object", "target", "--count", "3"),
        )
    )
    await publish_until_done(mosquitto, example)
    status, out, err = await example
    assert status == 0, err
    lines = out.splitlines()
    assert len(lines) == 3
    seqs = [int(re.match(r"target seq=(\d+) ", line).group(1)) for line in lines]  # type: ignore[union-attr]
    assert seqs == list(range(seqs[0], seqs[0] + 3))  # consecutive: nothing lost or repeated
    x, y, z = crafted_pose("run-a", seqs[0]).position_mm
    assert f"xyz_mm=[{x:.3f} {y:.3f} {z:.3f}]" in lines[0]
    assert "# 3 poses; duplicates dropped 0, gaps 0" in err
