"""Test hygiene shared by the whole suite."""

from __future__ import annotations

import asyncio
import os
import threading
from collections.abc import AsyncIterator, Iterator
from pathlib import Path

import pytest
from hypothesis import settings

from tests.broker import MosquittoBroker
from wmps_acq.demo.broker import find_mosquitto

# CI runs each property test on a fixed sequence of examples (a red build is then
# reproducible and never a coin toss); developers' runs keep exploring new ones.
settings.register_profile("ci", derandomize=True, print_blob=True)
settings.load_profile("ci" if os.environ.get("CI") else "default")

#: How long a test's helper threads get to finish after it returns (a join, not a sleep).
THREAD_JOIN_S = 5.0


@pytest.fixture(autouse=True)
def no_lingering_threads() -> Iterator[None]:
    """Fail any test that leaves a thread of its own running behind it."""
    before = set(threading.enumerate())
    yield
    left = [t for t in threading.enumerate() if t not in before and t.is_alive()]
    for thread in left:
        thread.join(THREAD_JOIN_S)
    alive = [t.name for t in left if t.is_alive() and not t.daemon]
    assert not alive, f"test left threads running: {alive}"


@pytest.fixture
def mosquitto(tmp_path: Path) -> Iterator[MosquittoBroker]:
    """A real mosquitto on a free 127.0.0.1 port with persistence in tmp_path.

    Skips (with the reason) where mosquitto is not installed. The broker is
    killed at teardown whatever state the test left it in.
    """
    if find_mosquitto() is None:
        pytest.skip("mosquitto is not installed (apt-get install mosquitto)")
    broker = MosquittoBroker(tmp_path / "mosquitto")
    broker.start()
    try:
        yield broker
    finally:
        broker.kill()


@pytest.fixture
async def no_lingering_tasks() -> AsyncIterator[None]:
    """Fail an async test that leaves asyncio tasks of its own running behind it.

    Opt in with ``pytestmark = pytest.mark.usefixtures("no_lingering_tasks")``.
    """
    before = asyncio.all_tasks()
    yield
    await asyncio.sleep(0)  # one loop pass: cancellations already requested complete
    left = [t for t in asyncio.all_tasks() - before - {asyncio.current_task()} if not t.done()]
    assert not left, f"test left tasks running: {left}"
