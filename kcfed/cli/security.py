"""The security flags ``kcfed-server``, ``kcfed-client`` and ``kcfed-router`` share.

Each is a ``typer.Option`` used as a parameter default; :func:`overrides` turns the parsed values
into zenoh config overrides (:func:`kcfed.protocol.security.security_overrides`).
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

import typer

if TYPE_CHECKING:
    from kcfed.protocol.security import Role

__all__ = [
    "ACL",
    "MTLS",
    "PASSWORD",
    "TLS_CA",
    "TLS_CERT",
    "TLS_KEY",
    "USER",
    "USRPWD_FILE",
    "overrides",
]

TLS_CA = typer.Option(
    None, "--tls-ca", help="CA certificate (PEM) that signed the other end's certificate."
)
TLS_CERT = typer.Option(
    None, "--tls-cert", help="This node's certificate (PEM): a server's listening one, or a"
    " client's under --mtls (CN = client id).",
)
TLS_KEY = typer.Option(None, "--tls-key", help="The private key (PEM) of --tls-cert.")
MTLS = typer.Option(
    False, "--mtls/--no-mtls", help="Mutual TLS: both ends show a certificate signed by --tls-ca."
)
USER = typer.Option(None, "--user", help="User name to authenticate with (zenoh usrpwd).")
PASSWORD = typer.Option(
    None, "--password", envvar="KCFED_PASSWORD", help="Its password (or set KCFED_PASSWORD)."
)
USRPWD_FILE = typer.Option(
    None, "--usrpwd-file", help="user:password lines that connecting clients must match."
)
ACL = typer.Option(
    None, "--acl", help="Zenoh access_control section (JSON5/JSON), e.g. from 'kcfed-router acl'."
)


def overrides(role: Role, **options: Any) -> dict[str, Any]:
    """Zenoh overrides from the parsed flags (``tls_ca=``, ..., ``acl=``); raises ``KcfedError``."""
    from kcfed.protocol.security import security_overrides  # imports zenoh: not at --help

    acl: Path | None = options.pop("acl", None)
    return security_overrides(role=role, acl_file=acl, **options)
