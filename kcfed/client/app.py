"""``run_client``: open one zenoh session and serve a client until the federation finishes.

zenoh is imported when :func:`run_client` is called, not with this module.
"""

from __future__ import annotations

import hashlib
import logging
import os
import socket
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from kcfed import malloc
from kcfed.client.runtime import ClientLoop
from kcfed.protocol.keys import DEFAULT_FEDERATION, Keys
from kcfed.protocol.messages import check_id

if TYPE_CHECKING:
    from kcfed.protocol.link import Session

log = logging.getLogger(__name__)

__all__ = ["default_client_id", "run_client"]


def default_client_id(hint: str = "", *, folder: str | os.PathLike[str] | None = None) -> str:
    """``<host>-<hint>``, or ``<host>-<folder name>-<hash>`` for a data folder, as a valid id.

    With ``folder`` the id ends in 6 hex digits of the SHA-256 of its resolved path, so
    ``siteA/f`` and ``siteB/f`` on one host get different ids while each keeps its own from one
    start to the next (moving or renaming the folder changes it: give ``--id`` to keep one).
    """
    suffix = ""
    if folder is not None:
        path = Path(folder).resolve()
        hint = hint or path.name
        suffix = "-" + hashlib.sha256(os.fsencode(path)).hexdigest()[:6]
    raw = f"{socket.gethostname()}-{hint}" if hint else socket.gethostname()
    clean = "".join(c if c.isalnum() or c in "_.-" else "-" for c in raw).strip("-.") or "client"
    return check_id(clean[: 64 - len(suffix)].rstrip("-.") + suffix)


def run_client(
    client: Any,
    *,
    client_id: str,
    connect: Sequence[str] = ("tcp/127.0.0.1:7447",),
    listen: Sequence[str] = (),
    mode: str = "client",
    federation: str = DEFAULT_FEDERATION,
    config_file: str | None = None,
    join_timeout: float | None = 60.0,
    exit_on_finish: bool = True,
    lease_ms: int | None = None,
    zenoh_overrides: Mapping[str, Any] | None = None,
    session: Session | None = None,
    shm: bool = True,
) -> int:
    """Serve ``client`` (a NumPyClient-shaped object) in the federation; returns tasks answered.

    Opens the zenoh session unless one is given; waits up to ``join_timeout`` seconds for the
    server (first to connect, then to be welcomed) and raises
    :class:`~kcfed.errors.TransportError` with a one-line reason if it does not come.
    ``shm=False`` turns off zenoh's shared-memory transport and kcfed's shared-memory payloads
    (for many sessions on one host: see docs/cli.md). The process keeps freed model-sized
    buffers for the next round (:func:`kcfed.malloc.tune`).
    """
    from kcfed.protocol.link import NO_SHM, build_config, open_session
    from kcfed.protocol.zenoh_transport import ZenohClientTransport

    check_id(client_id)
    malloc.tune()
    keys = Keys(federation)
    own = session is None
    if session is None:
        conf = build_config(
            mode=mode,
            connect=connect,
            listen=listen,
            config_file=config_file,
            connect_timeout_s=join_timeout,
            lease_ms=lease_ms,
            overrides={**({} if shm else NO_SHM), **(zenoh_overrides or {})},
        )
        where = f"to {', '.join(connect)}" if connect else ""
        session = open_session(conf, what=where)
    transport = ZenohClientTransport(session, keys, client_id, shm=shm)
    try:
        loop = ClientLoop(
            client, transport, client_id, join_timeout=join_timeout, exit_on_finish=exit_on_finish
        )
        return loop.run()
    finally:
        transport.close()
        if own:
            session.close()
