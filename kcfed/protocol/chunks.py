"""Large frames in chunks: :func:`split` on the sending side, :class:`Reassembler` on the other.

A zenoh router forwards a message on the thread that read it from its incoming link, and with
``CongestionControl.BLOCK`` that thread waits while the outgoing link's queue is full. One
model-sized message for a site behind a slow uplink therefore holds up everything else that
came in on the same link: the other sites' tasks wait their turn (site downloads run one after
another instead of side by side), and while it waits the router reads nothing from that link,
keep-alives included, so a transfer longer than the lease costs the sender its session. Sent in
chunks of :data:`CHUNK_BYTES`, round-robin over the receivers, each forward waits at most for
one chunk's room, every site's link stays busy, and nothing blocks for longer than a chunk
takes to drain (``bench/zenoh_fanout.py``, ``bench/wan.py``).

A chunk is ``b"KCFC"``, a 64-bit message id, its index, the number of chunks and the frame's
total size (little-endian, 28 bytes), then its slice of the frame. zenoh delivers one
publisher's messages on a key in order, so a receiver keeps one partial frame per sender: a
chunk that does not continue it (another id, an index out of turn, sizes that disagree) is
refused, and the partial is dropped. Memory grows with the bytes received, not with the size
a first chunk announces.
"""

from __future__ import annotations

import os
import struct
import threading
from collections.abc import Collection, Hashable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from typing import TypeVar

from kcfed.errors import ProtocolError

__all__ = [
    "CHUNK_BYTES",
    "CHUNK_HEADER_BYTES",
    "CHUNK_MAGIC",
    "MAX_CHUNK_BYTES",
    "Reassembler",
    "chunk_order",
    "is_chunk",
    "should_chunk",
    "split",
]

CHUNK_MAGIC = b"KCFC"
_HEAD = struct.Struct("<4sQIIQ")  # magic, message id, index, count, total frame bytes
CHUNK_HEADER_BYTES = _HEAD.size

CHUNK_BYTES = 256 << 10
"""The slice of a frame in one chunk. At 256 KiB a 22 MB model is 84 chunks; a router's queue
holds several, and a 10 Mbit/s uplink drains one in 0.2 s."""

MAX_CHUNK_BYTES = 4 << 20
"""The largest chunk a receiver takes (a larger one is refused: a receiver copies up to this
much before its inbox budget can hold it back)."""

_MAX_CHUNKS = 1 << 24


def should_chunk(nbytes: int, chunk_bytes: int) -> bool:
    """Whether a frame of ``nbytes`` goes in chunks (``chunk_bytes`` 0: never). Frames of up
    to two chunks go whole: splitting them gains nothing."""
    return chunk_bytes > 0 and nbytes > 2 * chunk_bytes


def split(frame: bytes | bytearray | memoryview, chunk_bytes: int = CHUNK_BYTES,
          message_id: int | None = None) -> list[bytes]:
    """``frame`` as chunks of ``chunk_bytes`` (the last one shorter), each with its header."""
    if not 1 <= chunk_bytes <= MAX_CHUNK_BYTES:
        raise ValueError(f"chunk_bytes must be in 1..{MAX_CHUNK_BYTES}, got {chunk_bytes}")
    view = memoryview(frame).cast("B")
    total = len(view)
    count = max(1, -(-total // chunk_bytes))
    if count > _MAX_CHUNKS:
        raise ValueError(f"a frame of {total} bytes would be {count} chunks")
    mid = int.from_bytes(os.urandom(8), "little") if message_id is None else int(message_id)
    out = []
    for i in range(count):
        head = _HEAD.pack(CHUNK_MAGIC, mid, i, count, total)
        out.append(head + view[i * chunk_bytes:(i + 1) * chunk_bytes])
    return out


def is_chunk(data: bytes | bytearray | memoryview) -> bool:
    """Whether ``data`` is a chunk (by its magic)."""
    return len(data) >= CHUNK_HEADER_BYTES and bytes(data[:4]) == CHUNK_MAGIC


_P = TypeVar("_P")


def chunk_order(client_ids: Sequence[str], parts: Sequence[_P], routes: Mapping[str, str],
                own_routers: Collection[str] = ()) -> Iterator[tuple[str, _P]]:
    """The order of a chunked send of ``parts`` to ``client_ids``: ``(client, part)`` pairs.

    Clients whose hellos named the same router (``routes``), other than a router the sender is
    connected to itself, sit behind one site link: they get the frame one after another, so the
    first of them can answer while the next still downloads. Each such group, and every other
    client, takes its turn chunk by chunk, so all sites' links are busy at once.
    """
    groups: dict[str, list[str]] = {}
    for cid in client_ids:
        r = routes.get(cid, "")
        groups.setdefault(f"r:{r}" if r and r not in own_routers else f"c:{cid}", []).append(cid)
    streams: list[Iterator[tuple[str, _P]]] = [
        iter([(cid, part) for cid in members for part in parts]) for members in groups.values()]
    while streams:
        going = []
        for stream in streams:
            item = next(stream, None)
            if item is not None:
                yield item
                going.append(stream)
        streams = going


@dataclass
class _Partial:
    message_id: int
    count: int
    total: int
    chunk_len: int
    next_index: int = 0
    parts: list[bytes] = field(default_factory=list)


class Reassembler:
    """Joins chunks back into frames, one partial frame per sender (thread-safe).

    :meth:`feed` returns the whole frame with its last chunk, ``None`` before it, and raises
    :class:`~kcfed.errors.ProtocolError` (reason ``chunk``, or ``too_large`` for a frame over
    ``max_bytes``) for a chunk that does not fit; the sender's partial frame is dropped then.
    """

    def __init__(self, max_bytes: int) -> None:
        self.max_bytes = int(max_bytes)
        self._partial: dict[Hashable, _Partial] = {}
        self._lock = threading.Lock()
        self.dropped = 0  # partial frames abandoned (a new frame began, or a chunk did not fit)

    def pending(self) -> int:
        """Senders with a partial frame."""
        with self._lock:
            return len(self._partial)

    def forget(self, sender: Hashable) -> None:
        """Drop ``sender``'s partial frame (it went away)."""
        with self._lock:
            if self._partial.pop(sender, None) is not None:
                self.dropped += 1

    def feed(self, sender: Hashable, data: bytes | bytearray | memoryview) -> bytes | None:
        if len(data) < CHUNK_HEADER_BYTES:
            raise ProtocolError(f"a chunk of {len(data)} bytes is shorter than its header",
                                reason="chunk")
        magic, mid, index, count, total = _HEAD.unpack_from(data)
        body = bytes(data[CHUNK_HEADER_BYTES:])
        with self._lock:
            try:
                return self._feed(sender, magic, mid, index, count, total, body)
            except ProtocolError:
                if self._partial.pop(sender, None) is not None:
                    self.dropped += 1
                raise

    def _feed(self, sender: Hashable, magic: bytes, mid: int, index: int, count: int,
              total: int, body: bytes) -> bytes | None:
        if magic != CHUNK_MAGIC:
            raise ProtocolError("not a chunk", reason="chunk")
        if total > self.max_bytes:
            raise ProtocolError(f"a chunked frame of {total} bytes is over the limit of"
                                f" {self.max_bytes}", reason="too_large")
        if not 1 <= count <= _MAX_CHUNKS or index >= count:
            raise ProtocolError(f"chunk {index} of {count}", reason="chunk")
        p = self._partial.get(sender)
        if index == 0:
            if p is not None:  # a new frame before the last one ended: that one is lost
                self.dropped += 1
            chunk_len = len(body)
            if chunk_len > MAX_CHUNK_BYTES:
                raise ProtocolError(f"a chunk of {chunk_len} bytes is over {MAX_CHUNK_BYTES}",
                                    reason="chunk")
            if count > 1 and not chunk_len * (count - 1) < total <= chunk_len * count:
                raise ProtocolError(f"{count} chunks of {chunk_len} bytes cannot hold {total}",
                                    reason="chunk")
            p = _Partial(mid, count, total, chunk_len)
            self._partial[sender] = p
        elif p is None or p.message_id != mid or p.next_index != index:
            expected = "a first chunk" if p is None else f"chunk {p.next_index} of {p.message_id:x}"
            raise ProtocolError(f"chunk {index} of frame {mid:x} where {expected} was due",
                                reason="chunk")
        elif count != p.count or total != p.total:
            raise ProtocolError("a chunk's count or size differs from its frame's first",
                                reason="chunk")
        last = index == count - 1
        want = p.total - p.chunk_len * (count - 1) if last else p.chunk_len
        if len(body) != want:
            raise ProtocolError(f"chunk {index} holds {len(body)} bytes, {want} due",
                                reason="chunk")
        p.parts.append(body)
        p.next_index += 1
        if not last:
            return None
        del self._partial[sender]
        return p.parts[0] if len(p.parts) == 1 else b"".join(p.parts)
