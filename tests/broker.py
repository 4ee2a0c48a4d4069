"""A real mosquitto broker for tests: free port, generated config, kill and restart.

Why a real broker and not a mock: the failure modes that matter (QoS 1 sessions
surviving a SIGKILL, last-will delivery, retained status) are properties of the
broker, so only the broker can show them (see guides/reliability.md).

The generated configuration:

- listens on 127.0.0.1 only, on a port that was free when the broker was made
  (never the shared 1883), anonymous clients allowed;
- persists sessions and retained messages in its own directory with
  ``autosave_interval 1``, so a SIGKILL loses at most the last second of broker
  state (the mosquitto default of 1800 s loses every acknowledged QoS 1 message);
- runs as the current user: started as root, mosquitto would otherwise switch to
  the ``mosquitto`` user, could not write a root-owned temporary directory and
  would drop every session silently.

`MosquittoBroker` keeps its port and persistence directory across `kill()` /
`start()`, which is what a broker outage looks like to a client; `pause()` /
`resume()` (SIGSTOP/SIGCONT) make a hung broker; `await saved()` returns once
the store is on disk (await it before a SIGKILL that the state must survive).
`Subscriber` is a persistent QoS 1 subscriber that reconnects by itself.

Measured with mosquitto 2.0.11 (worth knowing when writing tests against it):
a clean broker stop (SIGTERM) publishes the last wills of connected clients;
``max_queued_messages`` (default 1000) drops QoS 1 messages queued for a slow
or absent subscriber even on a persistent session.
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import pwd
import signal
import subprocess
import time
from pathlib import Path
from types import TracebackType
from typing import Self

import aiomqtt

from wmps_acq.demo.broker import find_mosquitto, free_tcp_port, port_accepts

#: How long a start may take before the broker counts as broken (s).
START_TIMEOUT_S = 10.0

#: Pause between two connection probes while waiting for the listener (s).
PROBE_INTERVAL_S = 0.01


class MosquittoBroker:
    """One mosquitto process on a fixed port with a persistent store in `workdir`.

    Use as a context manager or call `start()` / `stop()`; `kill()` simulates a
    crash (SIGKILL, no final save), `start()` afterwards brings the broker back on
    the same port with whatever it had saved.
    """

    def __init__(
        self,
        workdir: Path,
        *,
        executable: str | None = None,
        host: str = "127.0.0.1",
        port: int | None = None,
        extra_config: str = "",
    ) -> None:
        exe = executable or find_mosquitto()
        if exe is None:
            msg = "mosquitto is not installed (not on PATH nor in /usr/sbin)"
            raise FileNotFoundError(msg)
        self.executable = exe
        self.host = host
        self.port = port if port is not None else free_tcp_port(host)
        self.workdir = workdir
        self.persistence_dir = workdir / "persistence"
        self.persistence_dir.mkdir(parents=True, exist_ok=True)
        self.config_path = workdir / "mosquitto.conf"
        self.log_path = workdir / "mosquitto.log"
        self.config_path.write_text(self._config_text(extra_config), encoding="utf-8")
        self._proc: subprocess.Popen[bytes] | None = None

    def _persistence(self) -> list[str]:
        """The persistence settings (a test of the shipped broker config overrides them)."""
        return [
            "persistence true",
            f"persistence_location {self.persistence_dir}/",
            "autosave_interval 1",
        ]

    def _config_text(self, extra: str) -> str:
        user = pwd.getpwuid(os.geteuid()).pw_name
        lines = [
            f"user {user}",
            f"listener {self.port} {self.host}",
            "allow_anonymous true",
            *self._persistence(),
            f"log_dest file {self.log_path}",
            "log_type error",
            "log_type warning",
            "log_type notice",
            "log_type information",
            "connection_messages true",
            extra,
        ]
        return "\n".join(lines) + "\n"

    @property
    def db_path(self) -> Path:
        """The persistence file mosquitto writes at each autosave and on clean exit."""
        return self.persistence_dir / "mosquitto.db"

    @property
    def running(self) -> bool:
        """True while the broker process is alive."""
        return self._proc is not None and self._proc.poll() is None

    def log_tail(self, n_chars: int = 2000) -> str:
        """The end of the broker log, for assertion messages."""
        try:
            return self.log_path.read_text(encoding="utf-8", errors="replace")[-n_chars:]
        except FileNotFoundError:
            return "(no log)"

    def _spawn(self) -> subprocess.Popen[bytes]:
        if self.running:
            msg = f"mosquitto already running on port {self.port}"
            raise RuntimeError(msg)
        self._proc = subprocess.Popen(
            [self.executable, "-c", str(self.config_path)],
            stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        return self._proc

    def _exited_early(self, proc: subprocess.Popen[bytes]) -> RuntimeError:
        return RuntimeError(
            f"mosquitto exited with {proc.returncode} before listening on "
            f"{self.host}:{self.port}; log:\n{self.log_tail()}"
        )

    def _timed_out(self) -> TimeoutError:
        self.kill()
        return TimeoutError(
            f"mosquitto did not accept connections on {self.host}:{self.port} "
            f"within {START_TIMEOUT_S} s; log:\n{self.log_tail()}"
        )

    def start(self, timeout_s: float = START_TIMEOUT_S) -> None:
        """Start the broker and return once its port accepts connections."""
        proc = self._spawn()
        deadline = time.monotonic() + timeout_s
        while not port_accepts(self.host, self.port):
            if time.monotonic() > deadline:
                raise self._timed_out()
            try:
                proc.wait(PROBE_INTERVAL_S)  # doubles as the early-exit check
            except subprocess.TimeoutExpired:
                continue
            raise self._exited_early(proc)

    async def start_async(self, timeout_s: float = START_TIMEOUT_S) -> None:
        """`start()` for async tests: probes without blocking the event loop."""
        proc = self._spawn()
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                _, writer = await asyncio.open_connection(self.host, self.port)
            except OSError:
                if proc.poll() is not None:
                    raise self._exited_early(proc) from None
                if time.monotonic() > deadline:
                    raise self._timed_out() from None
                await asyncio.sleep(PROBE_INTERVAL_S)  # poll interval, not synchronisation
                continue
            writer.close()
            await writer.wait_closed()
            return

    async def saved(self, timeout_s: float = 5.0) -> None:
        """Return once the broker has written its store after this call.

        A test that is about to SIGKILL the broker awaits this so that what it
        set up (a persistent session, a retained message) is on disk: an
        observable condition, unlike a sleep of "long enough".
        """
        since_ns = time.time_ns()
        deadline = time.monotonic() + timeout_s
        while not self._saved_since(since_ns):
            if time.monotonic() > deadline:
                msg = f"mosquitto did not autosave within {timeout_s} s; log:\n{self.log_tail()}"
                raise TimeoutError(msg)
            await asyncio.sleep(PROBE_INTERVAL_S)  # poll interval, not synchronisation

    def _saved_since(self, since_ns: int) -> bool:
        try:
            return self.db_path.stat().st_mtime_ns > since_ns
        except FileNotFoundError:
            return False

    def pause(self) -> None:
        """Freeze the broker (SIGSTOP): connections stay open but nothing answers,
        which is how a hung broker or a silently broken network path looks."""
        if self._proc is not None:
            self._proc.send_signal(signal.SIGSTOP)

    def resume(self) -> None:
        """Undo `pause()` (SIGCONT): the broker processes what arrived meanwhile."""
        if self._proc is not None:
            self._proc.send_signal(signal.SIGCONT)

    def stop(self, timeout_s: float = 10.0) -> None:
        """Clean shutdown (SIGTERM): mosquitto saves its store before exiting."""
        self._end(signal.SIGTERM, timeout_s)

    def kill(self) -> None:
        """Crash the broker (SIGKILL): whatever was not autosaved is lost."""
        self._end(signal.SIGKILL, 10.0)

    def _end(self, sig: signal.Signals, timeout_s: float) -> None:
        proc = self._proc
        if proc is None:
            return
        if proc.poll() is None:
            proc.send_signal(sig)
            if sig != signal.SIGKILL:
                proc.send_signal(signal.SIGCONT)  # a paused broker must see the signal
            try:
                proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        self._proc = None

    def restart(self) -> None:
        """Clean stop then start on the same port and store."""
        self.stop()
        self.start()

    def __enter__(self) -> Self:
        self.start()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.kill()


class Subscriber:
    """A test subscriber that, like a careful real one, survives broker outages.

    QoS 1 subscriptions on a persistent session (fixed client id, clean_session
    False) by default, so the broker keeps messages for it while it is away; it
    reconnects and resubscribes by itself. Messages land in `messages`;
    `subscribed` is set while a connection with acknowledged subscriptions is up.
    """

    #: Pause between reconnection attempts (s): a retry interval, not synchronisation.
    RETRY_S = 0.05

    def __init__(
        self,
        broker: MosquittoBroker,
        topic_filters: list[str],
        *,
        client_id: str,
        persistent: bool = True,
    ) -> None:
        self.broker = broker
        self.topic_filters = topic_filters
        self.client_id = client_id
        self.persistent = persistent
        self.messages: asyncio.Queue[aiomqtt.Message] = asyncio.Queue()
        self.subscribed = asyncio.Event()
        self.connections = 0
        self._task: asyncio.Task[None] | None = None

    async def _run(self) -> None:
        while True:
            try:
                async with aiomqtt.Client(
                    self.broker.host,
                    self.broker.port,
                    identifier=self.client_id,
                    clean_session=not self.persistent,
                ) as client:
                    for topic_filter in self.topic_filters:
                        await client.subscribe(topic_filter, qos=1)
                    self.connections += 1
                    self.subscribed.set()
                    async for message in client.messages:
                        self.messages.put_nowait(message)
            except aiomqtt.MqttError:
                self.subscribed.clear()
                await asyncio.sleep(self.RETRY_S)

    async def get(self, timeout_s: float = 5.0) -> aiomqtt.Message:
        """The next message, or TimeoutError after `timeout_s`."""
        async with asyncio.timeout(timeout_s):
            return await self.messages.get()

    async def __aenter__(self) -> Self:
        self._task = asyncio.get_running_loop().create_task(self._run())
        async with asyncio.timeout(START_TIMEOUT_S):
            await self.subscribed.wait()
        return self

    async def __aexit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task
