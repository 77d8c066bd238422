"""Zenoh configuration and sessions: the flags of zenoh's own tools turned into a ``zenoh.Config``.

``build_config`` is the one place where kcfed's command-line options meet zenoh's config tree;
``open_session`` opens a session and maps zenoh's errors onto :class:`~kcfed.errors.TransportError`.
Library classes never open sessions: the CLI or ``run_*`` entry point does, once, and passes it
down (``with open_session(cfg) as session: ...``).
"""

from __future__ import annotations

import json
import logging
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import zenoh

from kcfed.errors import TransportError

log = logging.getLogger(__name__)

Session = zenoh.Session
"""The zenoh session type, for annotations outside this package (which never import zenoh)."""

__all__ = ["NO_SHM", "Session", "build_config", "open_session"]


NO_SHM: dict[str, Any] = {"transport/shared_memory/enabled": False}
"""zenoh overrides that turn its shared-memory transport off. Each session that has it on gives
its peers a shared-memory segment to map; one router session here stopped accepting sessions at
about 350 such peers (500 join with it off; bench/RESULTS.md)."""


def build_config(
    *,
    mode: str | None = None,
    connect: Sequence[str] = (),
    listen: Sequence[str] = (),
    config_file: str | Path | None = None,
    multicast_scouting: bool = False,
    connect_timeout_s: float | None = None,
    lease_ms: int | None = None,
    overrides: Mapping[str, Any] | None = None,
) -> zenoh.Config:
    """Build a zenoh config.

    Args:
        mode: ``router``, ``peer`` or ``client`` (zenoh's ``-m/--mode``).
        connect: endpoints to connect to (``-e/--connect``), e.g. ``tcp/127.0.0.1:7447``.
        listen: endpoints to listen on (``-l/--listen``).
        config_file: a zenoh JSON5 config file (``-c/--config``) applied first; flags override it.
        multicast_scouting: kcfed connects to explicit endpoints, so multicast scouting is off
            unless asked for.
        connect_timeout_s: how long opening waits for a ``connect`` endpoint (``None``: forever;
            a connected session reconnects by itself after a loss either way).
        lease_ms: the transport lease; a frozen peer is declared gone after about this long.
        overrides: more zenoh config keys (``"transport/link/tls/root_ca_certificate": "ca.pem"``).
    """
    try:
        conf = zenoh.Config.from_file(str(config_file)) if config_file else zenoh.Config()
    except Exception as exc:
        raise TransportError(f"cannot read zenoh config {config_file}: {exc}") from exc

    def put(key: str, value: Any) -> None:
        try:
            conf.insert_json5(key, json.dumps(value))
        except Exception as exc:
            raise TransportError(f"invalid zenoh config {key}={value!r}: {exc}") from exc

    if mode is not None:
        if mode not in ("router", "peer", "client"):
            raise TransportError(f"mode must be router, peer or client, got {mode!r}")
        put("mode", mode)
    if connect:
        put("connect/endpoints", list(connect))
        put("connect/exit_on_failure", False)
        timeout_ms = -1 if connect_timeout_s is None else max(1, int(connect_timeout_s * 1000))
        put("connect/timeout_ms", timeout_ms)
    if listen:
        put("listen/endpoints", list(listen))
    if not config_file or not multicast_scouting:
        put("scouting/multicast/enabled", bool(multicast_scouting))
    if lease_ms is not None:
        put("transport/link/tx/lease", int(lease_ms))
    for key, value in (overrides or {}).items():
        put(key, value)
    return conf


def open_session(conf: zenoh.Config, *, what: str = "") -> zenoh.Session:
    """Open a zenoh session; an unreachable endpoint becomes a one-line ``TransportError``."""
    try:
        return zenoh.open(conf)
    except Exception as exc:
        detail = str(exc).split(" at /")[0].strip()
        where = f" {what}" if what else ""
        raise TransportError(f"cannot open the zenoh session{where}: {detail}") from exc
