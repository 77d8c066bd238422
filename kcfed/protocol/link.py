"""Zenoh configuration and sessions: the flags of zenoh's own tools turned into a ``zenoh.Config``.

``build_config`` is the one place where kcfed's command-line options meet zenoh's config tree;
``open_session`` opens a session and maps zenoh's errors onto :class:`~kcfed.errors.TransportError`;
``check_endpoint`` refuses an endpoint zenoh could not use before anything connects.
Library classes never open sessions: the CLI or ``run_*`` entry point does, once, and passes it
down (``with open_session(cfg) as session: ...``).
"""

from __future__ import annotations

import ipaddress
import json
import logging
import threading
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import zenoh

from kcfed.errors import TransportError

log = logging.getLogger(__name__)

Session = zenoh.Session
"""The zenoh session type, for annotations outside this package (which never import zenoh)."""

__all__ = [
    "BLOCK_CLOSE_US",
    "LINK_PROTOCOLS",
    "NO_SHM",
    "Session",
    "build_config",
    "check_endpoint",
    "open_session",
]

LINK_PROTOCOLS = ("tcp", "udp", "tls", "quic", "ws", "unixsock-stream")
"""The link protocols this zenoh build opens (``unixsock-stream/PATH``; the others
``PROTO/HOST:PORT``)."""


def check_endpoint(endpoint: str, *, listen: bool = False) -> str:
    """``endpoint`` if zenoh can use it, else ``ValueError`` with a one-line reason.

    ``PROTO/HOST:PORT`` (``tcp``, ``udp``, ``tls``, ``quic``, ``ws``) with a host name, an IPv4
    address or a ``[bracketed]`` IPv6 one and a port from 1 to 65535 (0 too when listening: any
    free port), or ``unixsock-stream/PATH``. zenoh's ``?metadata`` and ``#config`` suffixes are
    kept as they are.
    """
    text = endpoint.strip()
    hint = "use PROTO/HOST:PORT, e.g. tcp/127.0.0.1:7447"
    proto, sep, address = text.partition("/")
    if not sep or not proto:
        raise ValueError(f"endpoint {endpoint!r} has no protocol: {hint}")
    if proto.endswith(":"):
        raise ValueError(f"endpoint {endpoint!r} is a URL, not a zenoh endpoint: {hint}")
    if proto not in LINK_PROTOCOLS:
        raise ValueError(
            f"endpoint {endpoint!r}: unknown protocol {proto!r} (one of"
            f" {', '.join(LINK_PROTOCOLS)}): {hint}"
        )
    address = address.split("#", 1)[0].split("?", 1)[0]
    if proto == "unixsock-stream":
        if not address:
            raise ValueError(f"endpoint {endpoint!r}: give a socket path, unixsock-stream/PATH")
        return text
    host, colon, port = address.rpartition(":")
    if not colon or not port:
        raise ValueError(f"endpoint {endpoint!r} has no port: {hint}")
    low = 0 if listen else 1
    if not port.isdigit() or not low <= int(port) <= 65535:
        raise ValueError(f"endpoint {endpoint!r}: port must be {low}-65535, got {port!r}")
    if host.startswith("[") and host.endswith("]"):
        try:
            ipaddress.IPv6Address(host[1:-1])
        except ValueError:
            raise ValueError(f"endpoint {endpoint!r}: {host} is not an IPv6 address") from None
    elif not host or not all(
        part and all(c.isalnum() or c in "-_" for c in part) for part in host.split(".")
    ):
        raise ValueError(f"endpoint {endpoint!r}: {host!r} is not a host name or address: {hint}")
    return text


BLOCK_CLOSE_KEY = "transport/link/tx/queue/congestion_control/block/wait_before_close"
ZENOH_BLOCK_CLOSE_US = 5_000_000
"""zenoh's default: a link whose blocking (``CongestionControl.BLOCK``) queue has had no room
for this long (µs) is closed, and every liveliness token behind it goes with it."""
BLOCK_CLOSE_US = 600_000_000
"""kcfed's value (10 min, the default round timeout). Behind a router, a model-sized message
for one slow site keeps the router's queue full for as long as that site's uplink takes to
drain it (tens of seconds at 10 Mbit/s), and zenoh's 5 s closed the links of healthy sites
mid-round (``bench/wan.py``). A dead peer is still found by its lease; a config file that sets
the key keeps its own value."""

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
    try:
        connect = [check_endpoint(e) for e in connect]
        listen = [check_endpoint(e, listen=True) for e in listen]
    except ValueError as exc:
        raise TransportError(str(exc)) from None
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
    if _get(conf, BLOCK_CLOSE_KEY) == ZENOH_BLOCK_CLOSE_US:  # not set by a config file
        put(BLOCK_CLOSE_KEY, BLOCK_CLOSE_US)
    for key, value in (overrides or {}).items():
        put(key, value)
    return conf


def _get(conf: zenoh.Config, key: str) -> Any:
    try:
        return json.loads(conf.get_json(key))
    except Exception:  # an older zenoh without the key
        return None


def open_session(conf: zenoh.Config, *, what: str = "") -> zenoh.Session:
    """Open a zenoh session; an unreachable endpoint becomes a one-line ``TransportError``.

    In the main thread zenoh opens the session on another one while this one waits, so a
    signal handler (SIGTERM, Ctrl-C) still runs: ``zenoh.open`` waiting for an endpoint (a
    connect timeout of -1 waits forever) does not return to Python until it connects. A session
    that opens after the wait was interrupted is closed.
    """
    if threading.current_thread() is not threading.main_thread():
        return _open(conf, what)
    box: dict[str, Any] = {}
    lock = threading.Lock()

    def opener() -> None:
        try:
            session = _open(conf, what)
        except BaseException as exc:
            box["error"] = exc
            return
        with lock:
            if box.get("abandoned"):
                session.close()
            else:
                box["session"] = session

    thread = threading.Thread(target=opener, name="kcfed-zenoh-open", daemon=True)
    thread.start()
    try:
        while thread.is_alive():
            thread.join(0.05)
    except BaseException:
        with lock:
            box["abandoned"] = True
            session = box.pop("session", None)
        if session is not None:
            session.close()
        raise
    if "error" in box:
        raise box["error"]
    return box["session"]


def _open(conf: zenoh.Config, what: str) -> zenoh.Session:
    try:
        return zenoh.open(conf)
    except Exception as exc:
        detail = str(exc).split(" at /")[0].strip()
        where = f" {what}" if what else ""
        raise TransportError(f"cannot open the zenoh session{where}: {detail}") from exc
