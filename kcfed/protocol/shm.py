"""How a large frame is put: from zenoh shared memory, or by lane ref.

Large frames (:data:`~kcfed.protocol.transport.SHM_MIN_BYTES` and up) are put from a zenoh
shared-memory buffer (:class:`ShmPayloads`): to a peer on the same host zenoh then hands over the
buffer instead of pushing the bytes through a socket, and to a remote peer, or one with shared
memory disabled, it sends the bytes as usual. A message sent to many clients is encoded once,
and copied into shared memory or written into the server's lane (:mod:`kcfed.protocol.lane`)
once (:class:`Prepared`). Anything that goes wrong with shared memory (no ``/dev/shm`` room,
pool full, a frame larger than the pool) falls back to a plain put; a failed lane write falls
back to zenoh.
"""

from __future__ import annotations

import logging
import os
import threading
from collections.abc import Sequence
from typing import Any

import numpy as np
import zenoh

from kcfed.protocol.chunks import split
from kcfed.protocol.codec import encode_parts, join_parts
from kcfed.protocol.lane import Lane, encode_ref
from kcfed.protocol.transport import SHM_MIN_BYTES

log = logging.getLogger(__name__)

__all__ = ["Prepared", "ShmPayloads", "lane_failed", "shared_payloads"]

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


def lane_failed(msg: str, *args: Any) -> None:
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
        self._chunks: list[Any] | None = None

    def payload(self) -> Any:
        if self._payload is None:
            shared = self._shm.from_parts(self.size, self._parts)
            self._payload = join_parts(self._parts) if shared is None else shared
        return self._payload

    def chunks(self, chunk_bytes: int) -> list[Any]:
        """The frame in chunks (:func:`kcfed.protocol.chunks.split`), as zenoh payloads, each
        made once however many clients receive it."""
        if self._chunks is None:
            self._chunks = [zenoh.ZBytes(c) for c in split(join_parts(self._parts), chunk_bytes)]
        return self._chunks

    def ref(self) -> bytes | None:
        """The lane ref, or ``None`` if the frame is small or the lane failed."""
        if self._lane is None or self.size < SHM_MIN_BYTES:
            return None
        if self._ref is None:
            try:
                self._ref = _write_parts(self._lane, self.size, self._parts)
            except OSError as exc:  # e.g. /dev/shm full: zenoh's way instead
                lane_failed("lane write of %d bytes failed (%r); sending through zenoh",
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

