"""zenoh sessions on 127.0.0.1 for tests that drive the transports directly (no kcfed process)."""

from __future__ import annotations

import socket

import zenoh


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def session(mode: str, port: int) -> zenoh.Session:
    """A router listening on ``port`` (``mode="router"``) or a client connected to it."""
    from kcfed.protocol.link import build_config, open_session

    ep = [f"tcp/127.0.0.1:{port}"]
    if mode == "router":
        return open_session(build_config(mode="router", listen=ep))
    return open_session(build_config(mode="client", connect=ep, connect_timeout_s=5))
