"""A throw-away PKI for TLS tests: a CA, a server and a client certificate, from openssl.

EC keys (prime256v1), valid two days: generated in well under a second.
"""

from __future__ import annotations

import subprocess
from pathlib import Path

_EC = ("-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes")


def openssl(*args: str, cwd: Path) -> None:
    subprocess.run(["openssl", *args], cwd=cwd, check=True, capture_output=True, timeout=30)


def _issue(name: str, cn: str, san: str | None, cwd: Path) -> None:
    """An EC key and a certificate for `cn` signed by the CA in `cwd`."""
    openssl("req", *_EC, "-keyout", f"{name}.key", "-out", f"{name}.csr", "-subj", f"/CN={cn}",
            cwd=cwd)  # fmt: skip
    extra: list[str] = []
    if san:
        (cwd / f"{name}.ext").write_text(f"subjectAltName={san}\n", encoding="utf-8")
        extra = ["-extfile", f"{name}.ext"]
    openssl("x509", "-req", "-in", f"{name}.csr", "-CA", "ca.crt", "-CAkey", "ca.key",
            "-CAcreateserial", "-out", f"{name}.crt", "-days", "2", *extra, cwd=cwd)  # fmt: skip


def make_pki(directory: Path, server_name: str) -> Path:
    """``directory`` (made) holding ca.crt/ca.key, server.crt/server.key (for
    ``server_name``, its only name) and client.crt/client.key (CN wmps-acq)."""
    directory.mkdir()
    openssl("req", "-x509", *_EC, "-keyout", "ca.key", "-out", "ca.crt", "-days", "2",
            "-subj", "/CN=wmps-test-ca", cwd=directory)  # fmt: skip
    _issue("server", server_name, f"DNS:{server_name}", directory)
    _issue("client", "wmps-acq", None, directory)
    return directory


def tls_listener(pki: Path, port: int) -> list[str]:
    """mosquitto configuration lines of a TLS listener on 127.0.0.1:``port`` with the
    server certificate of ``pki`` (`make_pki`), requiring a client certificate its CA
    signed."""
    return [
        f"listener {port} 127.0.0.1",
        f"cafile {pki / 'ca.crt'}",
        f"certfile {pki / 'server.crt'}",
        f"keyfile {pki / 'server.key'}",
        "require_certificate true",
    ]
