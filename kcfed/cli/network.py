"""The network flags of ``kcfed-server``, ``kcfed-client`` and ``kcfed-router`` (zenoh's names).

Each flag is a ``typer.Option`` used as a parameter default. ``-c/--config`` and the security
flags read the same in all three; ``-l/--listen``, ``-e/--connect``, ``-m/--mode`` and
``--lease-ms`` are declared here once per command, because each command's defaults differ: the
server listens on :data:`ENDPOINT` (mode router), a client connects to it (mode client), a router
listens on it unless told to connect or given a config. :func:`session_args` turns the parsed
flags into the session arguments of ``run_server``, ``run_client`` and ``run_router``.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

import typer

from kcfed.cli.common import check_endpoints, user_errors

if TYPE_CHECKING:
    from kcfed.protocol.security import Role

__all__ = [
    "ACL",
    "CLIENT_CONNECT",
    "CLIENT_LEASE_MS",
    "CLIENT_LISTEN",
    "CLIENT_MODE",
    "CONFIG",
    "ENDPOINT",
    "MTLS",
    "PASSWORD",
    "ROUTER_CONNECT",
    "ROUTER_LISTEN",
    "ROUTER_USER",
    "SERVER_CONNECT",
    "SERVER_LEASE_MS",
    "SERVER_LISTEN",
    "SERVER_MODE",
    "TLS_CA",
    "TLS_CERT",
    "TLS_KEY",
    "USER",
    "USRPWD_FILE",
    "session_args",
]

ENDPOINT = "tcp/127.0.0.1:7447"
"""Where a server listens, and a client connects, when neither is told otherwise."""


def _listen(help: str) -> Any:
    return typer.Option(None, "--listen", "-l", help=help)


def _connect(help: str) -> Any:
    return typer.Option(None, "--connect", "-e", help=help)


def _mode(default: str, help: str) -> Any:
    return typer.Option(default, "--mode", "-m", help=help)


def _lease_ms(help: str) -> Any:
    return typer.Option(None, "--lease-ms", min=100, help=help)


SERVER_LISTEN = _listen(f"Zenoh endpoint to listen on [default: {ENDPOINT}].")
SERVER_CONNECT = _connect("Zenoh endpoint to connect to (e.g. a router).")
SERVER_MODE = _mode("router", "Zenoh mode: router, peer, client.")
SERVER_LEASE_MS = _lease_ms(
    "Zenoh lease, ms: how soon clients see this server gone if frozen (zenoh's default: 10000)."
)

CLIENT_CONNECT = _connect(f"Server endpoint [default: {ENDPOINT}, unless --listen].")
CLIENT_LISTEN = _listen("Zenoh endpoint to listen on.")
CLIENT_MODE = _mode("client", "Zenoh mode: client, peer, router.")
CLIENT_LEASE_MS = _lease_ms(
    "Zenoh lease, ms: how soon the server sees this client gone if frozen"
    " [default: zenoh's, 10000]."
)

ROUTER_LISTEN = _listen(
    f"Endpoint to listen on [default: {ENDPOINT}, unless --connect or --config]."
)
ROUTER_CONNECT = _connect("Another router to connect to (retried until it is up).")

CONFIG = typer.Option(None, "--config", "-c", help="A zenoh JSON5 config file.")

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
ROUTER_USER = typer.Option(
    None, "--user", help="User name when connecting to another router."
)
PASSWORD = typer.Option(
    None, "--password", envvar="KCFED_PASSWORD", help="Its password (or set KCFED_PASSWORD)."
)
USRPWD_FILE = typer.Option(
    None, "--usrpwd-file", help="user:password lines that connecting clients must match."
)
ACL = typer.Option(
    None, "--acl", help="Zenoh access_control section (JSON5/JSON), e.g. from 'kcfed-router acl'."
)

_SECURITY = ("tls_ca", "tls_cert", "tls_key", "mtls", "user", "password", "usrpwd_file", "acl")
_PASSED_ON = ("mode", "lease_ms")


def session_args(role: Role, params: Mapping[str, Any]) -> dict[str, Any]:
    """The session arguments of ``run_server``, ``run_client`` or ``run_router`` (``listen``,
    ``connect``, ``config_file``, ``zenoh_overrides``, and ``mode`` and ``lease_ms`` where the
    command has them) from its parsed flags, ``params`` (``ctx.params``: ``listen``,
    ``connect``, ``config``, ``mode``, ``lease_ms``, ``tls_ca``, ..., ``acl``, by those names).

    The endpoints are defaulted as the command's ``--help`` says and checked: a bad one is a
    one-line usage error naming its flag. A security flag that cannot be used (a missing
    certificate, ``--mtls`` without ``--tls-ca``) is a one-line error too.
    """
    from kcfed.protocol.security import security_overrides  # imports zenoh: not at --help

    listen, connect = list(params.get("listen") or []), list(params.get("connect") or [])
    config: Path | None = params.get("config")
    if role == "client":
        connect = connect or ([] if listen else [ENDPOINT])
    elif not (connect or (role == "router" and config)):
        listen = listen or [ENDPOINT]
    args: dict[str, Any] = {
        "listen": check_endpoints(listen, "--listen", listen=True),
        "connect": check_endpoints(connect, "--connect"),
        "config_file": str(config) if config else None,
    }
    security = {k: params[k] for k in _SECURITY if k in params}
    with user_errors():
        args["zenoh_overrides"] = security_overrides(
            role=role, acl_file=security.pop("acl", None), **security
        )
    args.update((k, params[k]) for k in _PASSED_ON if k in params)
    return args
