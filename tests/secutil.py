"""Helpers of the security and router tests: certificates made with openssl, CLI argument lists."""

from __future__ import annotations

import shutil
import subprocess
from collections.abc import Sequence
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
MAKE_CERTS = ROOT / "deploy" / "make-certs.sh"


def make_certs(out: Path, clients: Sequence[str], servers: str = "server") -> Path:
    """A fresh CA in ``out`` with server certs (``servers``) and one client cert per id."""
    if shutil.which("openssl") is None:
        pytest.skip("openssl is not installed")
    subprocess.run(
        ["bash", str(MAKE_CERTS), str(out), *clients],
        check=True,
        capture_output=True,
        timeout=120,
        env={"PATH": "/usr/bin:/bin:/usr/local/bin", "SERVERS": servers, "BITS": "2048"},
    )
    return out


def server_tls(certs: Path, name: str = "server", *, mtls: bool = True) -> list[str]:
    """Flags of a listening side (server or router) with its own certificate."""
    args = ["--tls-ca", str(certs / "ca.pem"), "--tls-cert", str(certs / f"{name}.pem"),
            "--tls-key", str(certs / f"{name}.key")]
    return [*args, "--mtls"] if mtls else args


def client_tls(certs: Path, cid: str | None) -> list[str]:
    """Flags of a client: the CA, and its certificate under mTLS when ``cid`` is given."""
    args = ["--tls-ca", str(certs / "ca.pem")]
    if cid is not None:
        args += ["--tls-cert", str(certs / f"{cid}.pem"), "--tls-key", str(certs / f"{cid}.key"),
                 "--mtls"]
    return args


def server_args(endpoint_flags: Sequence[str], state: Path, *, rounds: int = 3,
                min_clients: int = 2, join_timeout: float = 60) -> list[str]:
    """``kcfed-server`` arguments without the launcher's default tcp listener."""
    return ["-m", "kcfed.server.cli", "--strategy", "fedavg", "--rounds", str(rounds),
            "--min-clients", str(min_clients), "--state", str(state), "--round-timeout", "60",
            "--join-timeout", str(join_timeout), "--no-progress", *endpoint_flags]


def client_args(cid: str, connect: str, extra: Sequence[str] = (), *,
                join_timeout: float = 60) -> list[str]:
    """``kcfed-client`` arguments of a toy client (``apps:make_client``)."""
    return ["-m", "kcfed.client.cli", "--id", cid, "--app", "apps:make_client",
            "--connect", connect, "--join-timeout", str(join_timeout), *extra]
