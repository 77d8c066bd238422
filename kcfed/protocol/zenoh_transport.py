"""The zenoh transports: :class:`ZenohServerTransport` and :class:`ZenohClientTransport`.

They declare everything on a session they are given (they never open one) and undeclare it on
``close``. Their zenoh callbacks only decode and enqueue (into an
:class:`~kcfed.protocol.inbox.Inbox`); the work happens on the caller's thread. Publishers
carrying models use ``CongestionControl.BLOCK`` and ``Reliability.RELIABLE``: zenoh's default
(DROP) silently loses large messages.

Large frames go from zenoh shared memory, or by lane ref to a peer on the same host
(:mod:`kcfed.protocol.shm`, :mod:`kcfed.protocol.lane`). Receivers copy the payload out at once
(``to_bytes``) before decoding it, so a peer that keeps writing into its buffer cannot change a
message after it was checked.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from typing import Any

import pydantic
import zenoh

from kcfed.errors import ProtocolError
from kcfed.protocol.chunks import (
    CHUNK_BYTES,
    CHUNK_HEADER_BYTES,
    MAX_CHUNK_BYTES,
    Reassembler,
    chunk_order,
    is_chunk,
    should_chunk,
    split,
)
from kcfed.protocol.codec import DEFAULT_MAX_MESSAGE_BYTES, decode
from kcfed.protocol.inbox import Inbox
from kcfed.protocol.keys import Keys
from kcfed.protocol.lane import LANE_MAGIC, LaneReader, check_probe, decode_ref, encode_ref
from kcfed.protocol.lane import open_lane as _open_lane
from kcfed.protocol.messages import Hello, InstanceClaims, Reply, Welcome, first_nonfinite
from kcfed.protocol.shm import Prepared, ShmPayloads, lane_failed, shared_payloads
from kcfed.protocol.transport import (
    SHM_MIN_BYTES,
    ClientTransport,
    Event,
    EventKind,
    ServerTransport,
)

log = logging.getLogger(__name__)

__all__ = ["ZenohClientTransport", "ZenohServerTransport"]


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
    lanes: _Lanes | None = None, seen: Any = None, chunks: Reassembler | None = None,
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
    elif chunks is not None and size <= MAX_CHUNK_BYTES + CHUNK_HEADER_BYTES:
        data = _payload(sample)  # at most a chunk's size is copied before it is reserved
        if is_chunk(data):
            try:
                whole = chunks.feed(key, data)
            except ProtocolError as exc:
                q.put(Event("rejected", cid, reason=exc.reason, detail=str(exc), key=key))
                return
            if whole is None:
                return
            data, size, shm = whole, len(whole), False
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


def _model_publisher(session: zenoh.Session, key: str) -> zenoh.Publisher:
    return session.declare_publisher(
        key,
        congestion_control=zenoh.CongestionControl.BLOCK,
        reliability=zenoh.Reliability.RELIABLE,
    )


class ZenohServerTransport(ServerTransport):
    """The server side over zenoh: membership from liveliness, hello/reply subscribers.

    A client's lane (the one its hello offered, if this server can read it) is remembered from
    its hello until its liveliness token goes away."""

    def __init__(
        self,
        session: zenoh.Session,
        keys: Keys,
        *,
        max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES,
        shm: bool = True,
        inbox_bytes: int | None = None,
        chunk_bytes: int = CHUNK_BYTES,
    ) -> None:
        self.keys = keys
        self.shm = shared_payloads() if shm else ShmPayloads(False)
        self.lane = _open_lane() if shm else None
        self._lanes = _Lanes(copy=True) if self.lane is not None else None
        self._session = session
        self.inbox = Inbox(inbox_bytes)
        self._max = max_message_bytes
        self.chunk_bytes = int(chunk_bytes)
        self.chunks = Reassembler(max_message_bytes)
        self.routes: dict[str, str] = {}  # client id -> the router its hello named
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
        if kind == "joined":
            self._claims.joined(cid)
        else:  # gone: its next hello, if it comes back, says again which lane it has
            self._claims.left(cid)
            self.chunks.forget(self.keys.reply(cid))
            self.routes.pop(cid, None)
            if self._lanes is not None:
                self._lanes.expected.pop(cid, None)
        self.inbox.put(Event(kind, cid, key=str(sample.key_expr)))

    def _on_message(self, sample: zenoh.Sample) -> None:
        _decode_event(self.inbox, self.keys, sample, self._max, from_client=True,
                      lanes=self._lanes, seen=self._seen, chunks=self.chunks)

    def _seen(self, cid: str | None, msg: Any) -> None:
        if cid is None or not isinstance(msg, Hello):
            return
        if msg.client_id == cid and not self._claims.claim(cid, msg.instance):
            return  # another process with a connected id: the engine refuses it
        ours = msg.client_id == cid
        if ours and msg.router:
            self.routes[cid] = msg.router
        else:
            self.routes.pop(cid, None)
        # a hello on a client's own key offering a lane: read its probe (same tmpfs and user?)
        if self._lanes is None:
            return
        if ours and msg.lane and check_probe(msg.lane, msg.lane_token):
            self._lanes.expected[cid] = msg.lane
        else:
            self._lanes.expected.pop(cid, None)

    def lane_for(self, client_id: str) -> str:
        if self.lane is None or self._lanes is None or client_id not in self._lanes.expected:
            return ""
        return self.lane.id

    def end_exchange(self) -> None:
        """Lane slots sent two exchanges ago may be rewritten now."""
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

    def _frame_payload(self, frame: bytes | bytearray) -> Any:
        """The frame as it will be put: copied into shared memory once if large (reusable)."""
        payload = self.shm.payload(frame)
        return bytes(payload) if isinstance(payload, memoryview) else payload

    def prepare_message(self, msg: pydantic.BaseModel) -> Prepared:
        """``msg`` ready to be sent to several clients (:class:`Prepared`): by lane ref to
        those with a lane, else through zenoh, with one copy each way at most."""
        return Prepared(msg, self.shm, self.lane)

    def send_many(self, client_ids: Sequence[str], frame: Any) -> None:
        """Send a :meth:`prepare_message`-d message, or one encoded frame, to several clients
        (one copy into shared memory, or into the lane, for all of them)."""
        if not client_ids:
            return
        if isinstance(frame, Prepared):
            expected = self._lanes.expected if self._lanes is not None else {}
            through_zenoh = []
            for cid in client_ids:
                ref = frame.ref() if cid in expected else None
                if ref is not None:
                    self._put(cid, ref)
                else:
                    through_zenoh.append(cid)
            if not through_zenoh:
                return
            if should_chunk(frame.size, self.chunk_bytes):
                self._put_chunks(through_zenoh, frame.chunks(self.chunk_bytes))
                return
            payload = frame.payload()
        elif isinstance(frame, zenoh.ZBytes):
            payload, through_zenoh = frame, list(client_ids)
        elif should_chunk(len(frame), self.chunk_bytes):
            self._put_chunks(client_ids, [zenoh.ZBytes(c) for c in split(frame, self.chunk_bytes)])
            return
        else:
            payload, through_zenoh = self._frame_payload(frame), list(client_ids)
        for cid in through_zenoh:
            self._put(cid, payload)

    def _put_chunks(self, client_ids: Sequence[str], parts: Sequence[Any]) -> None:
        """Chunked sends in :func:`chunk_order` (:mod:`kcfed.protocol.chunks`)."""
        info = self._session.info  # a client connected to this session itself is on its own link
        own = {str(info.zid())} | {str(z) for z in info.routers_zid()}
        for cid, part in chunk_order(client_ids, parts, self.routes, own):
            self._put(cid, part)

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


class ZenohClientTransport(ClientTransport):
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
        chunk_bytes: int = CHUNK_BYTES,
    ) -> None:
        self.keys = keys
        self.client_id = client_id
        self._session = session
        self.chunk_bytes = int(chunk_bytes)
        self.chunks = Reassembler(max_message_bytes)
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
                      lanes=self._lanes, seen=self._seen, chunks=self.chunks)

    def _seen(self, cid: str | None, msg: Any) -> None:
        if self._lanes is None or self.lane is None:
            return
        if isinstance(msg, Welcome) and msg.client_id == self.client_id:
            if msg.lane:  # the server reads our lane: its tasks and our replies go by lane
                self._lanes.expected[None] = msg.lane
            else:
                self._lanes.expected.pop(None, None)

    def hello_fields(self) -> dict[str, str]:
        fields = {} if self.lane is None else {"lane": self.lane.id, "lane_token": self.lane.token}
        routers = [str(z) for z in self._session.info.routers_zid()]
        if len(routers) == 1:  # a client session behind one router (peers may have several)
            fields["router"] = routers[0]
        return fields

    def reply_buffer(self, nbytes: int) -> memoryview | None:
        """A lane slot, if the server reads this client's lane and the reply is large;
        :meth:`send_reply` of it sends a lane ref."""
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
            lane_failed("no lane slot of %d bytes (%r); replying through zenoh", nbytes, exc)
            return None
        self._slot = (view, name)
        return view

    def is_status_key(self, key: str) -> bool:
        return key == self.keys.status

    def _on_server(self, sample: zenoh.Sample) -> None:
        up = sample.kind == zenoh.SampleKind.PUT
        if not up:  # what was on its way from it will not come
            self.chunks.forget(self.keys.task(self.client_id))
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
        if should_chunk(len(frame), self.chunk_bytes):  # (module docstring of chunks.py)
            for part in split(frame, self.chunk_bytes):
                self._reply.put(part)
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
