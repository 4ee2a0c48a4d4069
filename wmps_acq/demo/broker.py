"""A local MQTT broker for the demo: mosquitto when installed, else iotcore from pip.

The demo must run on a fresh machine with Python alone. mosquitto is preferred
(it is what the shop floor runs); without it, iotcore (an embedded broker that
installs with pip, the `demo` extra) was chosen after testing: it passed the
retained-status and last-will checks the service relies on, while amqtt 0.12.1
delivered a retained message to a client subscribed to another topic.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import socket
import subprocess
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

from wmps_acq.errors import TransportError

#: How long a broker may take to accept connections after it was started (s).
START_TIMEOUT_S = 10.0
MOSQUITTO_PATHS = ("/usr/sbin/mosquitto", "/usr/local/sbin/mosquitto")


def free_tcp_port(host: str = "127.0.0.1") -> int:
    """A TCP port nobody listens on right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        port: int = s.getsockname()[1]
        return port


def free_udp_port(host: str = "127.0.0.1") -> int:
    """A UDP port nobody is bound to right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind((host, 0))
        port: int = s.getsockname()[1]
        return port


def find_mosquitto() -> str | None:
    """The mosquitto executable, on PATH or where Debian installs it."""
    found = shutil.which("mosquitto")
    if found:
        return found
    return next((p for p in MOSQUITTO_PATHS if os.access(p, os.X_OK)), None)


def port_accepts(host: str, port: int) -> bool:
    """True when a TCP connection to (host, port) is accepted now."""
    try:
        with socket.create_connection((host, port), timeout=0.2):
            return True
    except OSError:
        return False


@contextlib.contextmanager
def _mosquitto(executable: str, host: str, port: int) -> Iterator[str]:
    with tempfile.TemporaryDirectory(prefix="wmps-demo-broker-") as tmp:
        config = Path(tmp) / "mosquitto.conf"
        # set_tcp_nodelay: without it the broker holds small messages back behind its
        # subscribers' delayed ACKs (as deploy/mosquitto/wmps-acq.conf explains)
        config.write_text(
            f"listener {port} {host}\nallow_anonymous true\nset_tcp_nodelay true\n",
            encoding="utf-8",
        )
        proc = subprocess.Popen(  # noqa: S603 - our own mosquitto lookup, fixed arguments
            [executable, "-c", str(config)],
            stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            start_new_session=True,  # Ctrl-C is the demo's to handle: the broker stops last
        )
        try:
            deadline = time.monotonic() + START_TIMEOUT_S
            while not port_accepts(host, port):
                if proc.poll() is not None or time.monotonic() > deadline:
                    err = proc.stderr.read().decode(errors="replace") if proc.stderr else ""
                    raise TransportError(f"mosquitto did not start on {host}:{port}: {err}")
                time.sleep(0.05)  # probing a port that is coming up
            yield f"mosquitto {executable}"
        finally:
            proc.terminate()
            try:
                proc.wait(5.0)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()


@contextlib.contextmanager
def _iotcore(host: str, port: int) -> Iterator[str]:
    try:
        import iotcore  # type: ignore[import-not-found, unused-ignore]
    except ImportError as exc:
        raise TransportError(
            "no MQTT broker for the demo: install mosquitto (apt-get install mosquitto) "
            "or the pip broker with: pip install 'wmps-acq[demo]'; "
            "or name one with --broker HOST:PORT"
        ) from exc
    broker = iotcore.Broker(port=port, listen=host)
    try:
        broker.start(timeout=START_TIMEOUT_S)
    except (OSError, RuntimeError) as exc:
        raise TransportError(f"iotcore broker did not start on {host}:{port}: {exc}") from exc
    try:
        yield f"iotcore {iotcore.__version__}"
    finally:
        broker.stop()


@contextlib.contextmanager
def local_broker(host: str = "127.0.0.1", port: int | None = None) -> Iterator[tuple[int, str]]:
    """Run a broker on ``host:port`` (a free port by default) for the block.

    Yields ``(port, description)``; raises `TransportError` with what to
    install when no broker can be started.
    """
    chosen = port if port is not None else free_tcp_port(host)
    executable = find_mosquitto()
    started = _mosquitto(executable, host, chosen) if executable else _iotcore(host, chosen)
    with started as description:
        yield chosen, description
