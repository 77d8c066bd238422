"""A zenoh router session that runs until stopped, logging who connects (``kcfed-router``).

No ``zenohd`` is installable here; a Python session in ``router`` mode routes between the client
sessions and routers connected to it, so servers and factories on different sites can reach each
other through a chain of these. Multicast scouting stays off.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import zenoh

from kcfed.protocol.link import build_config, open_session

log = logging.getLogger(__name__)

__all__ = ["run_router"]


def _describe(event: Any) -> str:
    link = event.link
    who = f" as {link.auth_identifier}" if getattr(link, "auth_identifier", None) else ""
    return f"{link.zid} {link.dst} -> {link.src}{who}"


def run_router(
    *,
    listen: Sequence[str] = ("tcp/127.0.0.1:7447",),
    connect: Sequence[str] = (),
    config_file: str | Path | None = None,
    zenoh_overrides: Mapping[str, Any] | None = None,
    stop: threading.Event | None = None,
    on_ready: Callable[[str], None] | None = None,
    zenoh_log: str | None = "warn",
) -> None:
    """Open a router session and serve until ``stop`` is set (or the thread is interrupted).

    Routers listed in ``connect`` may start later: the session retries them in the background.
    Every link that opens or closes is logged at INFO (the remote zenoh id, its address and, when
    it authenticated, its certificate CN or user name). ``zenoh_log`` turns on zenoh's own log
    on stderr at that level (``RUST_LOG`` wins): at ``warn`` it names refused TLS handshakes.
    """
    if zenoh_log:
        zenoh.init_log_from_env_or(zenoh_log)
    conf = build_config(
        mode="router",
        connect=connect,
        listen=listen,
        config_file=config_file,
        connect_timeout_s=None,
        overrides=zenoh_overrides,
    )
    where = f"listening on {', '.join(listen)}" if listen else "router"
    session = open_session(conf, what=where)
    stop = stop or threading.Event()
    listener = None
    try:

        def on_link(event: Any) -> None:
            try:
                up = event.kind == zenoh.SampleKind.PUT
                log.info("%s %s", "link up:" if up else "link down:", _describe(event))
            except Exception as exc:  # never let logging kill zenoh's thread
                log.debug("link event not described: %r", exc)

        try:
            listener = session.info.declare_link_events_listener(on_link, history=True)
        except Exception as exc:  # an older zenoh without link events: run without the log
            log.debug("no link events: %r", exc)
        zid = str(session.info.zid())
        log.info(
            "router %s up; listening on %s%s",
            zid,
            ", ".join(listen) or "nothing",
            f"; connecting to {', '.join(connect)}" if connect else "",
        )
        if on_ready is not None:
            on_ready(zid)
        while not stop.wait(0.5):
            pass
    finally:
        if listener is not None:
            try:
                listener.undeclare()
            except Exception as exc:
                log.debug("undeclare failed: %r", exc)
        session.close()
        log.info("router stopped")
