"""Transports: how the round engine and the client loop reach each other.

The engine sees a :class:`ServerTransport` (send a frame to a client, publish a status, take the
next :class:`Event`); the client loop sees a :class:`ClientTransport`. The zenoh implementations
below declare everything on a session they are given (they never open one) and undeclare it on
``close``. Their zenoh callbacks only decode and enqueue; the work happens on the caller's thread.
Publishers carrying models use ``CongestionControl.BLOCK`` and ``Reliability.RELIABLE``: zenoh's
default (DROP) silently loses large messages.

Large frames (:data:`SHM_MIN_BYTES` and up) are put from a zenoh shared-memory buffer
(:class:`ShmPayloads`): to a peer on the same host zenoh then hands over the buffer instead of
pushing the bytes through a socket (22 MB: 0.12 s → 0.03 s per round trip on loopback here), and
to a remote peer, or one with shared memory disabled, it sends the bytes as usual. A frame sent
to many clients is copied into shared memory once (:meth:`ZenohServerTransport.send_many`).
Receivers copy the payload out at once (``to_bytes``) before decoding it, so a peer that keeps
writing into its buffer cannot change a message after it was checked. Anything that goes wrong
with shared memory (no ``/dev/shm`` room, pool full, a frame larger than the pool) falls back to a
plain put.
"""

from __future__ import annotations

import logging
import os
import threading
import time
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Literal, Protocol

import numpy as np
import zenoh

from kcfed.errors import ProtocolError
from kcfed.protocol.codec import DEFAULT_MAX_MESSAGE_BYTES, decode, encode_parts, join_parts
from kcfed.protocol.keys import Keys
from kcfed.protocol.lane import LANE_MAGIC, Lane, LaneReader, check_probe, decode_ref, encode_ref
from kcfed.protocol.lane import open_lane as _open_lane
from kcfed.protocol.messages import Hello, InstanceClaims, Reply, Welcome, first_nonfinite

log = logging.getLogger(__name__)

EventKind = Literal["joined", "left", "message", "rejected", "server_up", "server_down"]

__all__ = [
    "INBOX_MIN_BYTES",
    "SHM_MIN_BYTES",
    "ClientTransport",
    "Event",
    "EventKind",
    "Inbox",
    "Prepared",
    "ServerTransport",
    "ShmPayloads",
    "ZenohClientTransport",
    "ZenohServerTransport",
    "shared_payloads",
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

    def send_reply(self, frame: bytes | bytearray | memoryview) -> None: ...

    def close(self) -> None: ...


INBOX_MIN_BYTES = 4 << 20
"""The smallest inbox budget: :class:`Inbox` holds at most about this much of undecided messages,
or four of the largest message seen, whichever is more."""


class Inbox:
    """The transport's event queue, bounded in bytes: back-pressure instead of a growing backlog.

    zenoh's callback threads :meth:`reserve` a message's bytes *before* copying it out of zenoh;
    while the queued messages already hold the budget, the callback waits, so the payload stays
    in zenoh's receive path and the sender's ``BLOCK`` publisher slows down, instead of replies
    piling up decoded in the receiver's memory. The bytes are given back when the consumer takes
    the event. The budget is ``max_bytes``, or adaptively ``max(INBOX_MIN_BYTES, 4 × the largest
    message seen)``. A message is always admitted when the queue holds no bytes (so one larger
    than the budget still passes), and a wait is bounded by ``max_wait_s``: past it the message
    is admitted anyway (counted in ``overflows``), so a stalled consumer can never stall zenoh's
    threads long enough to cost a session its lease (a blocked receive thread reads nothing from
    its link, keep-alives included; 0.5 s is well under the shortest lease kcfed's tests use).
    Membership events carry no bytes and never wait. ``close`` releases every waiter.
    """

    def __init__(self, max_bytes: int | None = None, *, max_wait_s: float = 0.5) -> None:
        self.max_bytes = max_bytes
        self.max_wait_s = float(max_wait_s)
        self._q: deque[tuple[Event, int]] = deque()
        self._cv = threading.Condition()
        self._closed = False
        self.queued_bytes = 0
        self.peak_bytes = 0
        self.largest = 0
        self.waits = 0
        self.overflows = 0

    def budget(self) -> int:
        if self.max_bytes is not None:
            return int(self.max_bytes)
        return max(INBOX_MIN_BYTES, 4 * self.largest)

    def reserve(self, nbytes: int) -> None:
        """Wait (bounded) until ``nbytes`` more fit the budget, then count them as queued."""
        with self._cv:
            self.largest = max(self.largest, nbytes)
            limit = self.budget()
            if self.queued_bytes > 0 and self.queued_bytes + nbytes > limit and not self._closed:
                self.waits += 1
                deadline = time.monotonic() + self.max_wait_s
                while self.queued_bytes > 0 and self.queued_bytes + nbytes > limit:
                    left = deadline - time.monotonic()
                    if self._closed:
                        break
                    if left <= 0:
                        self.overflows += 1
                        log.debug("inbox over budget for %.1f s: admitting %d bytes",
                                  self.max_wait_s, nbytes)
                        break
                    self._cv.wait(left)
            self.queued_bytes += nbytes
            self.peak_bytes = max(self.peak_bytes, self.queued_bytes)

    def put(self, ev: Event, nbytes: int = 0) -> None:
        """Queue ``ev``; ``nbytes`` is what :meth:`reserve` counted for it (given back on get)."""
        with self._cv:
            self._q.append((ev, nbytes))
            self._cv.notify_all()

    def get(self, timeout: float) -> Event | None:
        deadline = time.monotonic() + max(0.0, timeout)
        with self._cv:
            while not self._q:
                left = deadline - time.monotonic()
                if left <= 0:
                    return None
                self._cv.wait(left)
            ev, nbytes = self._q.popleft()
            if nbytes:
                self.queued_bytes -= nbytes
                self._cv.notify_all()
            return ev

    def close(self) -> None:
        with self._cv:
            self._closed = True
            self._cv.notify_all()

    def stats(self) -> dict[str, int]:
        """Budget, peak queued bytes, waits and overflows so far."""
        with self._cv:
            return {"budget_bytes": self.budget(), "peak_bytes": self.peak_bytes,
                    "waits": self.waits, "overflows": self.overflows}


def _payload(sample: zenoh.Sample) -> bytes:
    return sample.payload.to_bytes()


_REF_MAX = 256  # a lane ref is shorter than this


class _Lanes:
    """A transport's lane ends: what it may read (the expected lane of each sender) and with
    what. ``copy``: the frame is copied out of the peer's file before it is decoded (the server
    does, so a client rewriting its file cannot change a checked reply)."""

    def __init__(self, copy: bool) -> None:
        self.reader = LaneReader()
        self.copy = copy
        self.expected: dict[str | None, str] = {}  # sender (client id, None: the server) -> lane


def _decode_event(
    q: Inbox, keys: Keys, sample: zenoh.Sample, max_bytes: int, *, from_client: bool,
    lanes: _Lanes | None = None, seen: Any = None,
) -> None:
    key = str(sample.key_expr)
    cid = keys.client_of(key) if from_client else None
    size = len(sample.payload)
    shm = size >= SHM_MIN_BYTES and sample.payload.as_shm() is not None
    lane = False
    if size < _REF_MAX:
        data: Any = _payload(sample)
        if bytes(data[:4]) == LANE_MAGIC:
            try:
                if lanes is None:
                    raise ProtocolError("a lane ref, but no lane is open here", reason="lane")
                name, size = decode_ref(data, max_bytes)
                view = lanes.reader.view(name, size, lanes.expected.get(cid))
            except ProtocolError as exc:
                q.put(Event("rejected", cid, reason=exc.reason, detail=str(exc), key=key))
                return
            except Exception as exc:  # e.g. mmap refused: never kill zenoh's callback thread
                q.put(Event("rejected", cid, reason="lane", detail=repr(exc), key=key))
                return
            q.reserve(size)
            data = bytes(view) if lanes.copy else view
            del view
            shm = lane = True
        else:
            q.reserve(size)
    else:
        q.reserve(size)
        data = _payload(sample)
    try:
        msg = decode(data, max_bytes=max_bytes)
    except ProtocolError as exc:
        q.put(Event("rejected", cid, reason=exc.reason, detail=str(exc), key=key), size)
        return
    except Exception as exc:  # never let a hostile payload kill zenoh's callback thread
        q.put(Event("rejected", cid, reason="internal", detail=repr(exc), key=key), size)
        return
    checked, bad = False, None
    if isinstance(msg, Reply) and msg.results:  # on this (zenoh's) thread, not the engine's
        checked, bad = True, first_nonfinite(msg)
    if seen is not None:
        seen(cid, msg)
    q.put(Event("message", cid, message=msg, key=key, nbytes=size, shm=shm,
                finite_checked=checked, nonfinite=bad, lane=lane), size)


SHM_MIN_BYTES = 1 << 20
"""Frames at least this large go through shared memory (smaller ones gain nothing from it)."""
_SHM_POOL_MIN = 16 << 20
_SHM_DIR = "/dev/shm"


class ShmPayloads:
    """Turns large frames into zenoh shared-memory payloads, from one lazily created pool.

    One instance (:func:`shared_payloads`) serves every transport of a process, so a process
    with many sessions (a swarm of light clients) has one pool, not one each. The pool is sized
    on the first large frame (four of it, at least 16 MiB) and only created if ``/dev/shm`` has
    twice that free (a full tmpfs would crash the process when touched, not fail an
    allocation). :meth:`payload` never blocks: a full pool, a frame larger than the pool or any
    zenoh error gives back the frame itself for a plain put.
    """

    def __init__(self, enabled: bool = True, *, min_bytes: int = SHM_MIN_BYTES) -> None:
        self.enabled = bool(enabled) and hasattr(zenoh, "shm")
        self.min_bytes = int(min_bytes)
        self.pool_bytes = 0
        self.used = 0
        self.fallbacks = 0
        self._provider: Any = None
        self._lock = threading.Lock()

    def _pool(self, n: int) -> Any:
        if self._provider is None and self.enabled:
            size = max(_SHM_POOL_MIN, 4 * n)
            try:
                st = os.statvfs(_SHM_DIR)
                room = st.f_bavail * st.f_frsize
            except OSError:
                room = 0
            if room < 2 * size:
                log.debug("no shared memory: %s has %d bytes free, need %d", _SHM_DIR, room,
                          2 * size)
                self.enabled = False
                return None
            self._provider = zenoh.shm.ShmProvider.default_backend(size)
            self.pool_bytes = size
        return self._provider

    def _alloc(self, n: int) -> Any:
        """A shared-memory buffer of ``n`` bytes, or ``None`` (counted as a fallback)."""
        with self._lock:
            provider = self._pool(n)
            if provider is None or n > self.pool_bytes:
                self.fallbacks += 1
                return None
            return provider.alloc(n, policy=zenoh.shm.GarbageCollect())

    def payload(self, frame: bytes | bytearray | memoryview) -> Any:
        """A ``zenoh.ZBytes`` in shared memory holding ``frame``, or ``frame`` itself."""
        n = len(frame)
        if not self.enabled or n < self.min_bytes:
            return frame
        try:
            buf = self._alloc(n)
            if buf is None:
                return frame
            buf[0:n] = frame if not isinstance(frame, memoryview) else bytes(frame)
            self.used += 1
            return zenoh.ZBytes(buf)
        except Exception as exc:  # pool full, or no shared memory here: send it the plain way
            self.fallbacks += 1
            log.debug("frame of %d bytes not put through shared memory: %r", n, exc)
            return frame

    def from_parts(self, size: int, parts: Sequence[tuple[int, Any]]) -> Any:
        """The frame of :func:`~kcfed.protocol.codec.encode_parts` in shared memory, or
        ``None`` when it is small or shared memory is not available."""
        if not self.enabled or size < self.min_bytes:
            return None
        try:
            buf = self._alloc(size)
        except Exception as exc:
            self.fallbacks += 1
            log.debug("no shared memory for a %d-byte frame: %r", size, exc)
            buf = None
        if buf is None:
            return None
        for off, chunk in parts:  # ZShmMut takes only bytes/bytearray
            data = chunk if isinstance(chunk, (bytes, bytearray)) else chunk.tobytes()
            buf[off : off + len(data)] = data
        self.used += 1
        return zenoh.ZBytes(buf)


_lane_warned = False


def _lane_failed(msg: str, *args: Any) -> None:
    """A lane write failed (e.g. a small or full ``/dev/shm``): a warning the first time in the
    process, then debug lines (the frame goes through zenoh either way)."""
    global _lane_warned
    if _lane_warned:
        log.debug(msg, *args)
        return
    _lane_warned = True
    log.warning(msg + " (further lane failures are logged at debug level)", *args)


def _write_parts(lane: Lane, size: int, parts: Sequence[tuple[int, Any]]) -> bytes:
    """Write a frame's parts into a slot of ``lane``; the lane ref to send."""
    name, view = lane.acquire(size)
    dst = np.frombuffer(view, dtype=np.uint8)
    for off, chunk in parts:
        src = (np.frombuffer(chunk, dtype=np.uint8) if isinstance(chunk, (bytes, bytearray))
               else chunk.reshape(-1).view(np.uint8))
        dst[off : off + src.size] = src
    del dst
    view.release()
    return encode_ref(name, size)


class Prepared:
    """A message for several clients, put the way each can take it: by lane ref to a client
    with a lane, else as a zenoh payload (in zenoh shared memory when large); each built once,
    on first use."""

    def __init__(self, msg: Any, shm: ShmPayloads, lane: Lane | None) -> None:
        self.msg = msg
        self.size, self._parts = encode_parts(msg)
        self._shm, self._lane = shm, lane
        self._payload: Any = None
        self._ref: bytes | None = None

    def payload(self) -> Any:
        if self._payload is None:
            shared = self._shm.from_parts(self.size, self._parts)
            self._payload = join_parts(self._parts) if shared is None else shared
        return self._payload

    def ref(self) -> bytes | None:
        """The lane ref, or ``None`` if the frame is small or the lane failed."""
        if self._lane is None or self.size < SHM_MIN_BYTES:
            return None
        if self._ref is None:
            try:
                self._ref = _write_parts(self._lane, self.size, self._parts)
            except OSError as exc:  # e.g. /dev/shm full: zenoh's way instead
                _lane_failed("lane write of %d bytes failed (%r); sending through zenoh",
                             self.size, exc)
                self._lane = None
                return None
        return self._ref


_SHARED: ShmPayloads | None = None
_SHARED_LOCK = threading.Lock()


def shared_payloads() -> ShmPayloads:
    """The process's one :class:`ShmPayloads` (created on first use)."""
    global _SHARED
    with _SHARED_LOCK:
        if _SHARED is None:
            _SHARED = ShmPayloads()
        return _SHARED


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
        shm: bool = True,
        inbox_bytes: int | None = None,
    ) -> None:
        self.keys = keys
        self.shm = shared_payloads() if shm else ShmPayloads(False)
        self.lane = _open_lane() if shm else None
        self._lanes = _Lanes(copy=True) if self.lane is not None else None
        self._session = session
        self.inbox = Inbox(inbox_bytes)
        self._max = max_message_bytes
        self._claims = InstanceClaims()  # a refused duplicate's hello must not move the lane
        self._declared: list[Any] = []
        self._declared.append(
            session.liveliness().declare_subscriber(keys.alive("*"), self._on_alive, history=True)
        )
        for key in (keys.hello("*"), keys.reply("*")):
            self._declared.append(session.declare_subscriber(key, self._on_message))
        # Declared last: clients that see the server's token can count on its subscribers.
        self._token = session.liveliness().declare_token(keys.server)
        self._declared.append(self._token)

    def _on_alive(self, sample: zenoh.Sample) -> None:
        cid = self.keys.client_of(str(sample.key_expr))
        if cid is None:
            self.inbox.put(Event("rejected", None, reason="bad_key", key=str(sample.key_expr)))
            return
        kind: EventKind = "joined" if sample.kind == zenoh.SampleKind.PUT else "left"
        (self._claims.joined if kind == "joined" else self._claims.left)(cid)
        self.inbox.put(Event(kind, cid, key=str(sample.key_expr)))

    def _on_message(self, sample: zenoh.Sample) -> None:
        _decode_event(self.inbox, self.keys, sample, self._max, from_client=True,
                      lanes=self._lanes, seen=self._seen)

    def _seen(self, cid: str | None, msg: Any) -> None:
        # a hello on a client's own key offering a lane: read its probe (same tmpfs and user?)
        if self._lanes is None or cid is None or not isinstance(msg, Hello):
            return
        if msg.client_id == cid and not self._claims.claim(cid, msg.instance):
            return  # another process with a connected id: the engine refuses it
        if msg.client_id == cid and msg.lane and check_probe(msg.lane, msg.lane_token):
            self._lanes.expected[cid] = msg.lane
        else:
            self._lanes.expected.pop(cid, None)

    def lane_for(self, client_id: str) -> str:
        """This server's lane id if large frames to and from ``client_id`` go by lane, else
        empty (the welcome tells the client)."""
        if self.lane is None or self._lanes is None or client_id not in self._lanes.expected:
            return ""
        return self.lane.id

    def end_exchange(self) -> None:
        """An exchange of tasks is over: lane slots sent two exchanges ago may be rewritten."""
        if self.lane is not None:
            self.lane.end_exchange()

    def next_event(self, timeout: float) -> Event | None:
        return self.inbox.get(timeout)

    def _put(self, client_id: str, payload: Any) -> None:
        # Session.put, not a publisher declared per client: a declared publisher costs
        # 2-3 kB of the session's zenoh state per key (and the router's subscriber declarations it
        # asks for), i.e. per client of a swarm. Same QoS: put's reliability is RELIABLE.
        self._session.put(self.keys.task(client_id), payload,
                          congestion_control=zenoh.CongestionControl.BLOCK)

    def send(self, client_id: str, frame: bytes | bytearray) -> None:
        self.send_many([client_id], frame)

    def prepare(self, frame: bytes | bytearray) -> Any:
        """The frame as it will be put: copied into shared memory once if large (reusable)."""
        payload = self.shm.payload(frame)
        return bytes(payload) if isinstance(payload, memoryview) else payload

    def prepare_message(self, msg: Any) -> Prepared:
        """``msg`` ready to be sent to several clients (:class:`Prepared`): by lane ref to
        those with a lane, else through zenoh, with one copy each way at most."""
        return Prepared(msg, self.shm, self.lane)

    def send_many(self, client_ids: Sequence[str], frame: Any) -> None:
        """Send one frame, or a :meth:`prepare`-d or :meth:`prepare_message`-d one, to several
        clients (one copy into shared memory, or into the lane, for all of them)."""
        if not client_ids:
            return
        if isinstance(frame, Prepared):
            expected = self._lanes.expected if self._lanes is not None else {}
            for cid in client_ids:
                ref = frame.ref() if cid in expected else None
                self._put(cid, ref if ref is not None else frame.payload())
            return
        payload = frame if isinstance(frame, zenoh.ZBytes) else self.prepare(frame)
        for cid in client_ids:
            self._put(cid, payload)

    def publish_status(self, frame: bytes | bytearray) -> None:
        self._session.put(self.keys.status, frame,
                          congestion_control=zenoh.CongestionControl.BLOCK)

    def close(self) -> None:
        self.inbox.close()  # first: a callback waiting for inbox room must not hold up undeclare
        for obj in reversed(self._declared):
            _undeclare(obj)
        self._declared.clear()
        if self.lane is not None:
            self.lane.close()


class ZenohClientTransport:
    """The client side over zenoh: its task key, the server's presence and status."""

    def __init__(
        self,
        session: zenoh.Session,
        keys: Keys,
        client_id: str,
        *,
        max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES,
        shm: bool = True,
        inbox_bytes: int | None = None,
    ) -> None:
        self.keys = keys
        self.client_id = client_id
        self.shm = shared_payloads() if shm else ShmPayloads(False)
        self.lane = _open_lane() if shm else None
        self._lanes = _Lanes(copy=False) if self.lane is not None else None
        self._slot: tuple[memoryview, str] | None = None
        self.inbox = Inbox(inbox_bytes)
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
        _decode_event(self.inbox, self.keys, sample, self._max, from_client=False,
                      lanes=self._lanes, seen=self._seen)

    def _seen(self, cid: str | None, msg: Any) -> None:
        if self._lanes is None or self.lane is None:
            return
        if isinstance(msg, Welcome) and msg.client_id == self.client_id:
            if msg.lane:  # the server reads our lane: its tasks and our replies go by lane
                self._lanes.expected[None] = msg.lane
            else:
                self._lanes.expected.pop(None, None)

    def lane_offer(self) -> dict[str, str]:
        """The ``lane`` and ``lane_token`` fields of this client's hello (empty: no lane)."""
        if self.lane is None:
            return {}
        return {"lane": self.lane.id, "lane_token": self.lane.token}

    def reply_buffer(self, nbytes: int) -> memoryview | None:
        """A lane slot to build a reply of ``nbytes`` in, if the server reads this client's
        lane and the reply is large; :meth:`send_reply` of it sends a lane ref."""
        if (self.lane is None or self._lanes is None or None not in self._lanes.expected
                or nbytes < SHM_MIN_BYTES):
            return None
        try:
            # a new reply: the one before the last has been read by now (the server copies a
            # reply as it arrives, and sent the task we answer only after that round closed);
            # counted per reply built, so replayed tasks, which are never answered, do not count
            self.lane.end_exchange()
            name, view = self.lane.acquire(nbytes)
        except OSError as exc:
            _lane_failed("no lane slot of %d bytes (%r); replying through zenoh", nbytes, exc)
            return None
        self._slot = (view, name)
        return view

    def _on_server(self, sample: zenoh.Sample) -> None:
        up = sample.kind == zenoh.SampleKind.PUT
        self.inbox.put(Event("server_up" if up else "server_down", key=str(sample.key_expr)))

    def next_event(self, timeout: float) -> Event | None:
        return self.inbox.get(timeout)

    def send_hello(self, frame: bytes | bytearray) -> None:
        self._hello.put(frame)

    def send_reply(self, frame: bytes | bytearray | memoryview) -> None:
        slot, self._slot = self._slot, None
        if slot is not None and frame is slot[0]:  # built in a lane slot: send its ref
            self._reply.put(encode_ref(slot[1], len(frame)))
            return
        self._reply.put(self.shm.payload(frame))

    def close(self) -> None:
        self.inbox.close()
        for obj in reversed(self._declared):
            _undeclare(obj)
        self._declared.clear()
        if self.lane is not None:
            self.lane.close()


def _undeclare(obj: Any) -> None:
    try:
        obj.undeclare()
    except Exception as exc:  # already gone with a closed session
        log.debug("undeclare failed: %r", exc)
