"""An in-memory :class:`~kcfed.protocol.transport.ServerTransport` for tests and simulations.

Clients are plain functions ``handler(task) -> Reply | bytes | None`` called synchronously when the
engine sends them a task (or a secure aggregation's ``secagg_*`` request, answered the same way).
Every message still goes through the real codec (encode, then decode),
so the engine's validation is exercised exactly as over zenoh; a handler that returns ``None``
never answers (a timeout), one that returns ``bytes`` sends those raw bytes (a malformed message).
It keeps the base class's defaults for the optional methods (encode a message once, send it to
each client in turn, no lanes), so the engine runs the same code as over zenoh.
"""

from __future__ import annotations

import collections
import time
from collections.abc import Callable
from typing import Any

from kcfed.errors import ProtocolError
from kcfed.protocol.codec import decode, encode, peek_kind
from kcfed.protocol.keys import Keys
from kcfed.protocol.messages import (
    Hello,
    SecAggForward,
    SecAggKeyRing,
    SecAggUnmask,
    Task,
)
from kcfed.protocol.transport import Event, ServerTransport

Handler = Callable[[Any], Any]
"""``handler(task) -> Reply | bytes | None`` (or a ``secagg_*`` request -> its answer)."""

__all__ = ["MemoryTransport"]


class MemoryTransport(ServerTransport):
    """Server-side transport whose clients live in the same process."""

    def __init__(self, keys: Keys | None = None) -> None:
        self.keys = keys or Keys()
        self.handlers: dict[str, Handler] = {}
        self.sent: list[tuple[str, str]] = []  # (client_id, kind) of everything sent
        self.statuses: list[str] = []
        self._events: collections.deque[Event] = collections.deque()

    def add_client(self, client_id: str, handler: Handler, instance: str = "") -> None:
        """A client appears: its liveliness token, then its hello (of process ``instance``)."""
        self.handlers[client_id] = handler
        self._events.append(Event("joined", client_id, key=self.keys.alive(client_id)))
        self.inject(client_id, encode(Hello(client_id=client_id, instance=instance)))

    def remove_client(self, client_id: str) -> None:
        """A client's liveliness token goes away (it crashed or left)."""
        self.handlers.pop(client_id, None)
        self._events.append(Event("left", client_id, key=self.keys.alive(client_id)))

    def inject(self, client_id: str, frame: bytes | bytearray, key: str | None = None) -> None:
        """Deliver raw bytes as if published on ``key``: by default ``client_id``'s hello key
        for a hello and its reply key for anything else, as a real client does."""
        if key is None:
            key = (self.keys.hello(client_id) if peek_kind(frame) == "hello"
                   else self.keys.reply(client_id))
        try:
            msg = decode(bytes(frame))
        except ProtocolError as exc:
            self._events.append(
                Event("rejected", client_id, reason=exc.reason, detail=str(exc), key=key)
            )
            return
        self._events.append(Event("message", client_id, message=msg, key=key))

    # -- ServerTransport -------------------------------------------------------------------
    def send(self, client_id: str, frame: bytes | bytearray) -> None:
        msg = decode(bytes(frame))
        self.sent.append((client_id, msg.kind))
        handler = self.handlers.get(client_id)
        if handler is None or not isinstance(msg, Task | SecAggKeyRing | SecAggForward
                                                  | SecAggUnmask):
            return
        out = handler(msg)
        if out is None:
            return
        self.inject(client_id, out if isinstance(out, bytes | bytearray) else encode(out))

    def publish_status(self, frame: bytes | bytearray) -> None:
        self.statuses.append(decode(bytes(frame)).state)

    def next_event(self, timeout: float) -> Event | None:
        if self._events:
            return self._events.popleft()
        time.sleep(min(timeout, 0.01))
        return None

    def close(self) -> None:
        self.handlers.clear()
