"""Transports: how the round engine and the client loop reach each other.

The engine sees a :class:`ServerTransport` (send a frame to a client, publish a status, take the
next :class:`Event`); the client loop sees a :class:`ClientTransport`. Both are abstract base
classes: a transport implements the abstract methods and may override the others, whose
defaults are what a transport without shared memory or lanes does. The engine and the client
loop call every method directly, so the in-memory transport of the unit tests
(:class:`kcfed.server.MemoryTransport`) runs the same code paths as zenoh.

This module imports no zenoh. The zenoh implementations are in
:mod:`kcfed.protocol.zenoh_transport`, their bounded event queue in :mod:`kcfed.protocol.inbox`
and their shared-memory payloads in :mod:`kcfed.protocol.shm`.
"""

from __future__ import annotations

import time
from abc import ABC, abstractmethod
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import pydantic

from kcfed.protocol.codec import encode

EventKind = Literal["joined", "left", "message", "rejected", "server_up", "server_down"]

SHM_MIN_BYTES = 1 << 20
"""Frames at least this large may go through shared memory or a lane (smaller ones gain
nothing from it)."""

__all__ = [
    "SHM_MIN_BYTES",
    "ClientTransport",
    "Event",
    "EventKind",
    "ServerTransport",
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
    nbytes: int = 0  # the payload's size
    shm: bool = False  # the payload came in zenoh shared memory (a peer on this host)
    finite_checked: bool = False  # a reply's float arrays were checked for NaN/Inf on decode
    nonfinite: str | None = None  # then: ``model/array`` of the first bad one
    lane: bool = False  # the frame came by lane ref (:mod:`kcfed.protocol.lane`)


class ServerTransport(ABC):
    """What the round engine needs from the network.

    Abstract: :meth:`next_event`, :meth:`send`, :meth:`publish_status`, :meth:`close`. The
    others have defaults for a transport that puts every frame the plain way:
    :meth:`prepare_message` encodes, :meth:`send_many` sends to each client in turn,
    :meth:`lane_for` offers no lane and :meth:`end_exchange` does nothing.
    """

    @abstractmethod
    def next_event(self, timeout: float) -> Event | None:
        """The next event, or ``None`` after ``timeout`` seconds."""

    @abstractmethod
    def send(self, client_id: str, frame: bytes | bytearray) -> None:
        """Send an encoded message on the client's task key."""

    @abstractmethod
    def publish_status(self, frame: bytes | bytearray) -> None:
        """Publish an encoded Status on the federation's status key."""

    @abstractmethod
    def close(self) -> None:
        """Release what the transport declared; no event comes after."""

    def prepare_message(self, msg: pydantic.BaseModel) -> Any:
        """``msg`` ready to be sent to several clients with :meth:`send_many`, built once
        however many receive it. Default: the encoded frame."""
        return encode(msg)

    def send_many(self, client_ids: Sequence[str], payload: Any) -> None:
        """Send one :meth:`prepare_message`-d message (or an encoded frame) to several
        clients. Default: :meth:`send` to each in turn."""
        for cid in client_ids:
            self.send(cid, payload)

    def lane_for(self, client_id: str) -> str:
        """This server's lane id if large frames to and from ``client_id`` go by lane (the
        welcome tells the client), else empty. Default: empty (no lanes)."""
        return ""

    def end_exchange(self) -> None:
        """An exchange of tasks is over (frames sent before it need not stay readable).
        Default: nothing to do."""
        return None


class ClientTransport(ABC):
    """What the client loop needs from the network.

    Abstract: :meth:`next_event`, :meth:`send_hello`, :meth:`send_reply`, :meth:`close`. The
    others have defaults for a transport without lanes and without key expressions:
    :meth:`hello_fields` says nothing, :meth:`reply_buffer` gives no buffer and
    :meth:`is_status_key` takes every key for the status key.
    """

    @abstractmethod
    def next_event(self, timeout: float) -> Event | None:
        """The next event, or ``None`` after ``timeout`` seconds."""

    @abstractmethod
    def send_hello(self, frame: bytes | bytearray) -> None:
        """Send an encoded Hello on this client's hello key."""

    @abstractmethod
    def send_reply(self, frame: bytes | bytearray | memoryview) -> None:
        """Send an encoded Reply on this client's reply key (a frame :meth:`reply_buffer`
        gave is sent from where it was built)."""

    @abstractmethod
    def close(self) -> None:
        """Release what the transport declared; no event comes after."""

    def hello_fields(self) -> dict[str, str]:
        """The fields of this client's hello that the transport knows: ``lane`` and
        ``lane_token`` (its same-host lane) and ``router`` (the router it reaches the server
        through). Default: empty (no lane, no router)."""
        return {}

    def reply_buffer(self, nbytes: int) -> memoryview | None:
        """A writable buffer to build a reply of ``nbytes`` in, for :meth:`send_reply` to send
        from. Default: ``None`` (the reply is built in memory of its own)."""
        return None

    def is_status_key(self, key: str) -> bool:
        """Whether ``key``, the key an event arrived on, is the federation's status key (only
        the server may publish there). Default: ``True`` (a transport that does not tell keys
        apart has only the server's messages)."""
        return True
