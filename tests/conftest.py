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
    """Fail any test that leaves a thread of its own running behind it (daemon or not:
    the project's own helper threads are daemons, and a leak of one must show)."""
    before = set(threading.enumerate())
    yield
    left = [t for t in threading.enumerate() if t not in before and t.is_alive()]
    for thread in left:
        thread.join(THREAD_JOIN_S)
    alive = [t.name for t in left if t.is_alive()]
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


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """Every async test runs with `no_lingering_tasks`, named in its fixture closure at
    collection right after the thread check, where ``usefixtures`` would put it: set up
    before the test's own fixtures, it is torn down after them (so a publisher fixture's
    tasks are gone before it looks), and its event loop before the thread check (whose
    join would otherwise wait on the loop's executor)."""
    for item in items:
        if not (isinstance(item, pytest.Function) and asyncio.iscoroutinefunction(item.obj)):
            continue
        names = item.fixturenames
        if "no_lingering_tasks" not in names:
            names.insert(names.index("no_lingering_threads") + 1, "no_lingering_tasks")


@pytest.fixture
async def no_lingering_tasks() -> AsyncIterator[None]:
    """Fail an async test that leaves asyncio tasks of its own running behind it
    (applied to every async test by `pytest_collection_modifyitems`)."""
    before = asyncio.all_tasks()
    yield
    await asyncio.sleep(0)  # one loop pass: cancellations already requested complete
    left = [t for t in asyncio.all_tasks() - before - {asyncio.current_task()} if not t.done()]
    assert not left, f"test left tasks running: {left}"
