"""The shipped deployment files: the systemd unit and the broker configuration."""

from __future__ import annotations

import asyncio
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

import aiomqtt
import pytest

from tests.broker import MosquittoBroker, Subscriber
from wmps_acq.config.models import UdpInputConfig
from wmps_acq.demo.broker import find_mosquitto

DEPLOY = Path(__file__).resolve().parent.parent / "deploy"
INSTALLED_EXE = "/opt/wmps-acq/bin/wmps-acq"


def test_unit_passes_systemd_analyze_verify(tmp_path: Path) -> None:
    analyze = shutil.which("systemd-analyze")
    if analyze is None:
        pytest.skip("systemd-analyze is not available on this machine")
    text = (DEPLOY / "wmps-acq.service").read_text()
    assert INSTALLED_EXE in text
    # verify checks that ExecStart exists: point it at this installation's command
    here = str(Path(sys.executable).with_name("wmps-acq"))
    unit = tmp_path / "wmps-acq.service"
    unit.write_text(text.replace(INSTALLED_EXE, here))
    result = subprocess.run(
        [analyze, "verify", str(unit)], capture_output=True, text=True, check=False
    )
    assert result.returncode == 0, result.stdout + result.stderr


def test_unit_is_notify_watchdog_restart_unprivileged_and_hardened() -> None:
    settings = dict(
        line.split("=", 1)
        for line in (DEPLOY / "wmps-acq.service").read_text().splitlines()
        if "=" in line and not line.startswith("#")
    )
    assert settings["Type"] == "notify"
    assert float(settings["WatchdogSec"]) > 0
    assert settings["Restart"] == "on-failure"
    assert settings["User"] not in ("root", "0")
    assert settings["NoNewPrivileges"] == "yes"
    assert settings["ProtectSystem"] == "strict"
    assert settings["RestartPreventExitStatus"] == "2"  # a bad config is not retried


def test_the_paths_the_unit_names_are_made_by_install_sh() -> None:
    unit = (DEPLOY / "wmps-acq.service").read_text()
    install = (DEPLOY / "install.sh").read_text()
    docs = next(line for line in unit.splitlines() if line.startswith("Documentation="))
    for url in docs.split("=", 1)[1].split():
        assert url.startswith("file://")
        assert url.removeprefix("file://") in install, url
    for path in ("/opt/wmps-acq", "/etc/wmps-acq/config.toml"):
        assert path in unit
        assert path in install
    assert "User=wmps-acq" in unit
    assert "--user-group" in install  # the unit's Group=wmps-acq, whatever login.defs says


def test_a_configuration_error_is_the_exit_status_of_the_main_process(tmp_path: Path) -> None:
    """RestartPreventExitStatus= looks at the main process only (systemd.service(5), and
    service_shall_restart() tests main_exec_status): an ExecStartPre= check-config failing
    with 2 is restarted by Restart=on-failure every RestartSec=, for ever. So nothing but
    ExecStart= may stop on a bad configuration, and ExecStart= itself exits 2 on one."""
    lines = (DEPLOY / "wmps-acq.service").read_text().splitlines()
    execs = [line.split("=", 1) for line in lines if line.startswith("Exec")]
    assert [key for key, _ in execs] == ["ExecStart"], execs  # no pre/post/condition step
    argv = shlex.split(execs[0][1])
    assert argv[0] == INSTALLED_EXE
    config_at = argv.index("--config") + 1
    bad = tmp_path / "config.toml"
    bad.write_text('[mqtt]\nport = "1883"\n', encoding="utf-8")
    argv[0] = str(Path(sys.executable).with_name("wmps-acq"))
    argv[config_at] = str(bad)
    result = subprocess.run(argv, capture_output=True, text=True, timeout=60, check=False)
    assert result.returncode == 2, result.stderr
    assert "mqtt.port" in result.stderr
    assert "Traceback" not in result.stderr


def test_shipped_receive_buffer_limit_covers_the_default_request_and_is_installed() -> None:
    lines = (DEPLOY / "sysctl.d" / "60-wmps-acq.conf").read_text().splitlines()
    settings = {
        key.strip(): value.strip()
        for key, _, value in (line.partition("=") for line in lines)
        if value and not key.lstrip().startswith("#")
    }
    default_request = UdpInputConfig.model_fields["rcvbuf_bytes"].default
    assert int(settings["net.core.rmem_max"]) >= default_request
    assert "/etc/sysctl.d/60-wmps-acq.conf" in (DEPLOY / "install.sh").read_text()


class _BrokerWithPersistence(MosquittoBroker):
    """A test mosquitto whose persistence settings are the given lines, nothing else."""

    def __init__(self, workdir: Path, persistence: list[str]) -> None:
        self._lines = persistence
        super().__init__(workdir)

    def _persistence(self) -> list[str]:
        return [
            f"persistence_location {self.persistence_dir}/"
            if line.startswith("persistence_location")
            else line
            for line in self._lines
        ]


def _shipped_persistence() -> list[str]:
    keys = {"persistence", "persistence_location", "autosave_interval", "autosave_on_changes",
            "max_queued_messages", "persistent_client_expiration"}  # fmt: skip
    shipped = (DEPLOY / "mosquitto" / "wmps-acq.conf").read_text().splitlines()
    return [line for line in shipped if line.split(" ", 1)[0] in keys]


async def _queued_message_survives_sigkill(broker: MosquittoBroker) -> bool:
    broker.start()
    try:
        async with Subscriber(broker, ["cell/poses"], client_id="offline-sub"):
            pass  # a persistent session with a QoS 1 subscription; the subscriber leaves
        async with aiomqtt.Client(broker.host, broker.port) as client:
            await client.publish("cell/poses", b"queued while away", qos=1)
        # longer than the shipped autosave interval, far shorter than mosquitto's default
        await asyncio.sleep(2.5)  # the crash comes "a while" later: a duration, not a sync
        broker.kill()
        await broker.start_async()
        async with Subscriber(broker, ["cell/poses"], client_id="offline-sub") as sub:
            try:
                message = await sub.get(timeout_s=2.0)
            except TimeoutError:
                return False
        return message.payload == b"queued while away"
    finally:
        broker.kill()


@pytest.mark.skipif(find_mosquitto() is None, reason="mosquitto is not installed")
async def test_shipped_broker_persistence_survives_a_crash(tmp_path: Path) -> None:
    """deploy/mosquitto keeps a queued QoS 1 pose across SIGKILL; Debian's default does not."""
    shipped = _shipped_persistence()
    assert "autosave_interval 1" in shipped
    assert await _queued_message_survives_sigkill(_BrokerWithPersistence(tmp_path / "a", shipped))
    default = ["persistence true", "persistence_location /var/lib/mosquitto/"]
    assert not await _queued_message_survives_sigkill(
        _BrokerWithPersistence(tmp_path / "b", default)
    )
