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


def _link_key(link: Any) -> tuple[str, str, str]:
    return (str(link.zid), str(link.dst), str(link.src))


class _LinkLog:
    """Logs each link once when it opens and once when it closes.

    Fed by zenoh's link events and by polling ``session.info.links()`` (links that open while
    the listener is being declared are not always reported as events).
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._up: dict[tuple[str, str, str], str] = {}

    def up(self, link: Any) -> None:
        key = _link_key(link)
        who = getattr(link, "auth_identifier", None)
        text = f"{key[0]} {key[1]} -> {key[2]}" + (f" as {who}" if who else "")
        with self._lock:
            if key in self._up:
                return
            self._up[key] = text
        log.info("link up: %s", text)

    def down(self, key: tuple[str, str, str]) -> None:
        with self._lock:
            text = self._up.pop(key, None)
        if text is not None:
            log.info("link down: %s", text)

    def on_event(self, event: Any) -> None:
        try:
            if event.kind == zenoh.SampleKind.PUT:
                self.up(event.link)
            else:
                self.down(_link_key(event.link))
        except Exception as exc:  # never let logging kill zenoh's thread
            log.debug("link event not logged: %r", exc)

    def poll(self, session: zenoh.Session) -> None:
        try:
            links = list(session.info.links())
        except Exception as exc:
            log.debug("cannot list links: %r", exc)
            return
        for link in links:
            self.up(link)
        now = {_link_key(link) for link in links}
        with self._lock:
            gone = [k for k in self._up if k not in now]
        for key in gone:
            self.down(key)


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
    links = _LinkLog()
    try:
        try:
            listener = session.info.declare_link_events_listener(links.on_event, history=True)
        except Exception as exc:  # an older zenoh without link events: polling only
            log.debug("no link events: %r", exc)
        zid = str(session.info.zid())
        log.info(
            "router %s up; listening on %s%s",
            zid,
            ", ".join(listen) or "the config's endpoints",
            f"; connecting to {', '.join(connect)}" if connect else "",
        )
        if on_ready is not None:
            on_ready(zid)
        links.poll(session)
        while not stop.wait(0.5):
            links.poll(session)
    finally:
        if listener is not None:
            try:
                listener.undeclare()
            except Exception as exc:
                log.debug("undeclare failed: %r", exc)
        session.close()
        log.info("router stopped")
