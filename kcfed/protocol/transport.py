"""Transports: how the round engine and the client loop reach each other.

The engine sees a :class:`ServerTransport` (send a frame to a client, publish a status, take the
next :class:`Event`); the client loop sees a :class:`ClientTransport`. The zenoh implementations
below declare everything on a session they are given (they never open one) and undeclare it on
``close``. Their zenoh callbacks only decode and enqueue; the work happens on the caller's thread.
Publishers carrying models use ``CongestionControl.BLOCK`` and ``Reliability.RELIABLE``: zenoh's
default (DROP) silently loses large messages.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from dataclasses import dataclass, field
from typing import Any, Literal, Protocol

import zenoh

from kcfed.errors import ProtocolError
from kcfed.protocol.codec import DEFAULT_MAX_MESSAGE_BYTES, decode
from kcfed.protocol.keys import Keys

log = logging.getLogger(__name__)

EventKind = Literal["joined", "left", "message", "rejected", "server_up", "server_down"]

__all__ = [
    "ClientTransport",
    "Event",
    "EventKind",
    "ServerTransport",
    "ZenohClientTransport",
    "ZenohServerTransport",
]


@dataclass(frozen=True)
class Event:
    """Something that happened on the network, in arrival order.

    ``client_id`` is the id taken from the key the event arrived on (not from the message), so the
    engine can check that a message's claimed id matches its key.
    """

    kind: EventKind
    client_id: str | None = None
    message: Any = None
    reason: str = ""
    detail: str = ""
    key: str = ""
    received: float = field(default_factory=time.monotonic)


class ServerTransport(Protocol):
    """What the round engine needs from the network."""

    def next_event(self, timeout: float) -> Event | None:
        """The next event, or ``None`` after ``timeout`` seconds."""
        ...

    def send(self, client_id: str, frame: bytes | bytearray) -> None:
        """Send an encoded message on the client's task key."""
        ...

    def publish_status(self, frame: bytes | bytearray) -> None:
        """Publish an encoded Status on the federation's status key."""
        ...

    def close(self) -> None: ...


class ClientTransport(Protocol):
    """What the client loop needs from the network."""

    def next_event(self, timeout: float) -> Event | None: ...

    def send_hello(self, frame: bytes | bytearray) -> None: ...

    def send_reply(self, frame: bytes | bytearray) -> None: ...

    def close(self) -> None: ...


class _Queue:
    def __init__(self) -> None:
        self._q: queue.SimpleQueue[Event] = queue.SimpleQueue()

    def put(self, ev: Event) -> None:
        self._q.put(ev)

    def get(self, timeout: float) -> Event | None:
        try:
            return self._q.get(timeout=max(0.0, timeout))
        except queue.Empty:
            return None


def _payload(sample: zenoh.Sample) -> bytes:
    return sample.payload.to_bytes()


def _decode_event(
    q: _Queue, keys: Keys, sample: zenoh.Sample, max_bytes: int, *, from_client: bool
) -> None:
    key = str(sample.key_expr)
    cid = keys.client_of(key) if from_client else None
    try:
        msg = decode(_payload(sample), max_bytes=max_bytes)
    except ProtocolError as exc:
        q.put(Event("rejected", cid, reason=exc.reason, detail=str(exc), key=key))
        return
    except Exception as exc:  # never let a hostile payload kill zenoh's callback thread
        q.put(Event("rejected", cid, reason="internal", detail=repr(exc), key=key))
        return
    q.put(Event("message", cid, message=msg, key=key))


def _model_publisher(session: zenoh.Session, key: str) -> zenoh.Publisher:
    return session.declare_publisher(
        key,
        congestion_control=zenoh.CongestionControl.BLOCK,
        reliability=zenoh.Reliability.RELIABLE,
    )


class ZenohServerTransport:
    """The server side over zenoh: membership from liveliness, hello/reply subscribers."""

    def __init__(
        self,
        session: zenoh.Session,
        keys: Keys,
        *,
        max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES,
    ) -> None:
        self.keys = keys
        self._session = session
        self._q = _Queue()
        self._max = max_message_bytes
        self._lock = threading.Lock()
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._declared: list[Any] = []
        self._declared.append(
            session.liveliness().declare_subscriber(keys.alive("*"), self._on_alive, history=True)
        )
        for key in (keys.hello("*"), keys.reply("*")):
            self._declared.append(session.declare_subscriber(key, self._on_message))
        self._status_pub = _model_publisher(session, keys.status)
        self._declared.append(self._status_pub)
        # Declared last: clients that see the server's token can count on its subscribers.
        self._token = session.liveliness().declare_token(keys.server)
        self._declared.append(self._token)

    def _on_alive(self, sample: zenoh.Sample) -> None:
        cid = self.keys.client_of(str(sample.key_expr))
        if cid is None:
            self._q.put(Event("rejected", None, reason="bad_key", key=str(sample.key_expr)))
            return
        kind: EventKind = "joined" if sample.kind == zenoh.SampleKind.PUT else "left"
        self._q.put(Event(kind, cid, key=str(sample.key_expr)))

    def _on_message(self, sample: zenoh.Sample) -> None:
        _decode_event(self._q, self.keys, sample, self._max, from_client=True)

    def next_event(self, timeout: float) -> Event | None:
        return self._q.get(timeout)

    def send(self, client_id: str, frame: bytes | bytearray) -> None:
        key = self.keys.task(client_id)
        with self._lock:
            pub = self._publishers.get(key)
            if pub is None:
                pub = self._publishers[key] = _model_publisher(self._session, key)
        pub.put(bytes(frame) if isinstance(frame, memoryview) else frame)

    def forget(self, client_id: str) -> None:
        """Drop the cached publisher of a client that left."""
        with self._lock:
            pub = self._publishers.pop(self.keys.task(client_id), None)
        if pub is not None:
            _undeclare(pub)

    def publish_status(self, frame: bytes | bytearray) -> None:
        self._status_pub.put(frame)

    def close(self) -> None:
        with self._lock:
            pubs = list(self._publishers.values())
            self._publishers.clear()
        for obj in [*pubs, *reversed(self._declared)]:
            _undeclare(obj)
        self._declared.clear()


class ZenohClientTransport:
    """The client side over zenoh: its task key, the server's presence and status."""

    def __init__(
        self,
        session: zenoh.Session,
        keys: Keys,
        client_id: str,
        *,
        max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES,
    ) -> None:
        self.keys = keys
        self.client_id = client_id
        self._q = _Queue()
        self._max = max_message_bytes
        self._declared: list[Any] = []
        self._declared.append(session.declare_subscriber(keys.task(client_id), self._on_message))
        self._declared.append(session.declare_subscriber(keys.status, self._on_message))
        self._declared.append(
            session.liveliness().declare_subscriber(keys.server, self._on_server, history=True)
        )
        self._hello = _model_publisher(session, keys.hello(client_id))
        self._reply = _model_publisher(session, keys.reply(client_id))
        self._declared += [self._hello, self._reply]
        # Declared after the subscribers, so the server never sees us before our task route.
        self._declared.append(session.liveliness().declare_token(keys.alive(client_id)))

    def _on_message(self, sample: zenoh.Sample) -> None:
        _decode_event(self._q, self.keys, sample, self._max, from_client=False)

    def _on_server(self, sample: zenoh.Sample) -> None:
        up = sample.kind == zenoh.SampleKind.PUT
        self._q.put(Event("server_up" if up else "server_down", key=str(sample.key_expr)))

    def next_event(self, timeout: float) -> Event | None:
        return self._q.get(timeout)

    def send_hello(self, frame: bytes | bytearray) -> None:
        self._hello.put(frame)

    def send_reply(self, frame: bytes | bytearray) -> None:
        self._reply.put(frame)

    def close(self) -> None:
        for obj in reversed(self._declared):
            _undeclare(obj)
        self._declared.clear()


def _undeclare(obj: Any) -> None:
    try:
        obj.undeclare()
    except Exception as exc:  # already gone with a closed session
        log.debug("undeclare failed: %r", exc)
