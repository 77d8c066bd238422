"""Same-host lanes: large frames through files in ``/dev/shm`` that both peers map.

zenoh-python copies every payload on both ends: a sender's frame into zenoh's shared memory
(``ZShmMut`` takes only ``bytes``), and a receiver's ``ZBytes.to_bytes`` out of it (a zero fill
and a copy, holding the GIL). For a 22 MB model that is about 2.5 memory passes per hop. A lane
skips them between two peers on one host: the sender writes the frame straight into a file of
its lane (a task's arrays from the strategy's buffers; a reply's deltas computed in place), and
zenoh carries only a *lane ref*, a 40-byte frame naming the file and the frame's size.

Protocol 3 negotiates it:

1. A client's ``hello`` names its lane and a random token, which it wrote into the lane's probe
   file.
2. The server reads that probe file. The lane is on for that client only if the file exists,
   holds the token, is a regular file of the server's own user and is readable by nobody else.
   So the two share a ``/dev/shm`` and a user. The ``welcome`` then carries ``lane`` (the
   server's own lane id).
3. From then on, frames of :data:`~kcfed.protocol.transport.SHM_MIN_BYTES` and up between them
   go by lane ref; everything else, and every other peer, goes through zenoh.

A receiver only maps regular files owned by its own user, mode ``0600``, whose names match
:data:`NAME_RE` and belong to the lane it expects (the server's, for a client; the client's own
announced lane, for the server). The server copies a reply out of the client's file (one
pass) before decoding it, so a client that rewrites its file later cannot change a checked
message. A client decodes a task in place: its arrays are read-only views of the server's
file, valid while the task runs (see :meth:`Lane.end_exchange`).

A lane's files are unlinked when the lane is closed (at exit too); files left by a process that
died are removed by the next lane of the same user (:func:`sweep`). A slot's pages are reserved
when it is created (``posix_fallocate``), so a full ``/dev/shm`` fails there, and the frame goes
through zenoh, instead of crashing the writer on its first touch. Lanes trust the user, not
the peer: only processes of the same user can open the files, and such a process could as
well signal or trace its peer.
"""

from __future__ import annotations

import atexit
import logging
import mmap
import os
import re
import secrets
import stat
import threading
from collections import OrderedDict
from dataclasses import dataclass

import msgpack

from kcfed.errors import DecodeError

log = logging.getLogger(__name__)

__all__ = [
    "LANE_DIR",
    "LANE_MAGIC",
    "NAME_RE",
    "Lane",
    "LaneReader",
    "check_probe",
    "decode_ref",
    "encode_ref",
    "open_lane",
    "sweep",
]

LANE_DIR = "/dev/shm"
LANE_MAGIC = b"KCFL"
"""The first bytes of a lane ref (a kcfed frame starts with ``KCF\\x01``)."""
ID_RE = re.compile(r"^kcfed-lane-(\d{1,10})-([0-9a-f]{16})$")
NAME_RE = re.compile(r"^(kcfed-lane-\d{1,10}-[0-9a-f]{16})-(\d{1,9})$")
"""A lane file: ``<lane id>-<slot number>``."""
_GRANULE = 1 << 20
_MAX_FILES = 16  # free slots kept per lane beyond this are unlinked
_MAX_MAPPED = 64  # a reader keeps at most this many peer files mapped


def encode_ref(name: str, size: int) -> bytes:
    """The lane ref of a frame of ``size`` bytes at the start of lane file ``name``."""
    return LANE_MAGIC + msgpack.packb({"file": name, "size": int(size)}, use_bin_type=True)


def decode_ref(data: bytes | bytearray | memoryview, max_bytes: int) -> tuple[str, int]:
    """``(file name, frame size)`` of a lane ref; :class:`DecodeError` (reason ``lane``) if it
    is malformed, names no lane file or announces a frame over ``max_bytes``."""
    if len(data) > 256 or bytes(data[:4]) != LANE_MAGIC:
        raise DecodeError("not a lane ref", reason="lane")
    try:
        obj = msgpack.unpackb(bytes(data[4:]), raw=False, strict_map_key=True)
    except Exception as exc:
        raise DecodeError(f"lane ref is not msgpack: {exc}", reason="lane") from exc
    if not isinstance(obj, dict) or set(obj) != {"file", "size"}:
        raise DecodeError("lane ref must be a map of file and size", reason="lane")
    name, size = obj["file"], obj["size"]
    if not isinstance(name, str) or not NAME_RE.match(name):
        raise DecodeError(f"lane ref names no lane file: {name!r}", reason="lane")
    if not isinstance(size, int) or isinstance(size, bool) or not 0 < size <= max_bytes:
        raise DecodeError(f"lane ref size {size!r} is not in 1..{max_bytes}", reason="lane")
    return name, size


def _own_private_file(fd: int) -> os.stat_result | None:
    st = os.fstat(fd)
    if not stat.S_ISREG(st.st_mode) or st.st_uid != os.getuid() or st.st_mode & 0o077:
        return None
    return st


def check_probe(lane_id: str, token: str, directory: str = LANE_DIR) -> bool:
    """Whether ``lane_id``'s probe file is here, ours (same user, mode 0600) and holds
    ``token``: then its owner and this process share a tmpfs and a user."""
    if not ID_RE.match(lane_id) or not re.fullmatch(r"[0-9a-f]{32}", token):
        return False
    try:
        fd = os.open(os.path.join(directory, f"{lane_id}-probe"),
                     os.O_RDONLY | os.O_NOFOLLOW | os.O_CLOEXEC)
    except OSError:
        return False
    try:
        if _own_private_file(fd) is None:
            return False
        return os.read(fd, 64) == token.encode()
    except OSError:
        return False
    finally:
        os.close(fd)


@dataclass
class _Slot:
    name: str
    capacity: int
    mm: mmap.mmap


class Lane:
    """This process's outgoing lane: numbered files in ``directory``, reused in turns.

    :meth:`acquire` gives a writable slot of at least ``size`` bytes for one frame. Slots taken
    since the last :meth:`end_exchange` are busy; at ``end_exchange`` they start cooling, and
    those already cooling become free. A frame's file is thus rewritten two exchanges after it
    was sent at the earliest: by then its receivers have answered it (or were timed out, and a
    late answer is refused as stale). The server ends an exchange when a round's exchange
    returns; a client before it builds each large reply.
    """

    def __init__(self, directory: str = LANE_DIR) -> None:
        self.directory = directory
        self.pid = os.getpid()
        self.id = f"kcfed-lane-{self.pid}-{secrets.token_hex(8)}"
        self.token = secrets.token_hex(16)
        self._lock = threading.Lock()
        self._count = 0
        self._busy: list[_Slot] = []
        self._cooling: list[_Slot] = []
        self._free: list[_Slot] = []
        self._closed = False
        self._write(f"{self.id}-probe", self.token.encode())

    def _path(self, name: str) -> str:
        return os.path.join(self.directory, name)

    def _new_file(self, name: str) -> int:
        """A descriptor of a new private file ``name`` (mode 0600; an existing one is an error)."""
        return os.open(self._path(name), os.O_CREAT | os.O_EXCL | os.O_RDWR | os.O_CLOEXEC, 0o600)

    def _write(self, name: str, data: bytes) -> None:
        fd = self._new_file(name)
        try:
            os.write(fd, data)
        finally:
            os.close(fd)

    def _create(self, size: int) -> _Slot:
        capacity = -(-size // _GRANULE) * _GRANULE
        name = f"{self.id}-{self._count}"
        self._count += 1
        fd = self._new_file(name)
        try:
            # reserve the pages now: on a full tmpfs this fails here (ENOSPC, and the frame goes
            # through zenoh), where a mere ftruncate would let the first write crash (SIGBUS)
            os.posix_fallocate(fd, 0, capacity)
            mm = mmap.mmap(fd, capacity, mmap.MAP_SHARED, mmap.PROT_READ | mmap.PROT_WRITE)
        except BaseException:
            os.close(fd)
            os.unlink(self._path(name))
            raise
        os.close(fd)
        return _Slot(name, capacity, mm)

    def _drop(self, slot: _Slot) -> None:
        try:
            slot.mm.close()
        except BufferError:  # still exported (a view of it is alive): unmapped when it dies
            pass
        try:
            os.unlink(self._path(slot.name))
        except OSError:
            pass

    def acquire(self, size: int) -> tuple[str, memoryview]:
        """A slot for a frame of ``size`` bytes: its file name and a writable view of them."""
        with self._lock:
            if self._closed:
                raise OSError("lane closed")
            fits = [s for s in self._free if s.capacity >= size]
            if fits:
                slot = min(fits, key=lambda s: s.capacity)
                self._free.remove(slot)
            else:
                if self._free:  # too small for this frame: replace the smallest
                    self._drop(self._free.pop(self._free.index(
                        min(self._free, key=lambda s: s.capacity))))
                slot = self._create(size)
            self._busy.append(slot)
            return slot.name, memoryview(slot.mm)[:size]

    def end_exchange(self) -> None:
        """The busy slots start cooling; the cooling ones become free."""
        with self._lock:
            self._free += self._cooling
            self._cooling, self._busy = self._busy, []
            while len(self._free) > _MAX_FILES:
                self._drop(self._free.pop(0))

    def files(self) -> int:
        with self._lock:
            return len(self._busy) + len(self._cooling) + len(self._free)

    def close(self) -> None:
        """Unlink every file of the lane (peers keep what they have mapped). A no-op in a forked
        child: the files are its parent's."""
        with self._lock:
            if self._closed or os.getpid() != self.pid:
                return
            self._closed = True
            slots = self._busy + self._cooling + self._free
            self._busy, self._cooling, self._free = [], [], []
        for slot in slots:
            self._drop(slot)
        try:
            os.unlink(self._path(f"{self.id}-probe"))
        except OSError:
            pass


class LaneReader:
    """Maps peers' lane files read-only (at most :data:`_MAX_MAPPED` at a time)."""

    def __init__(self, directory: str = LANE_DIR) -> None:
        self.directory = directory
        self._maps: OrderedDict[str, mmap.mmap] = OrderedDict()
        self._lock = threading.Lock()

    def view(self, name: str, size: int, lane_id: str | None) -> memoryview:
        """A read-only view of the first ``size`` bytes of lane file ``name`` of lane
        ``lane_id``; :class:`DecodeError` (reason ``lane``) if it is not one we may read."""
        m = NAME_RE.match(name)
        if m is None or lane_id is None or m.group(1) != lane_id:
            raise DecodeError(f"lane file {name!r} is not of the expected lane", reason="lane")
        with self._lock:
            mm = self._maps.get(name)
            if mm is not None:
                self._maps.move_to_end(name)
            else:
                mm = self._open(name)
                self._maps[name] = mm
                while len(self._maps) > _MAX_MAPPED:
                    self._maps.popitem(last=False)  # unmapped once no view of it is alive
        if size > len(mm):
            raise DecodeError(f"lane ref of {size} bytes, file {name} has {len(mm)}",
                              reason="lane")
        return memoryview(mm)[:size]

    def _open(self, name: str) -> mmap.mmap:
        try:
            fd = os.open(os.path.join(self.directory, name),
                         os.O_RDONLY | os.O_NOFOLLOW | os.O_CLOEXEC)
        except OSError as exc:
            raise DecodeError(f"cannot open lane file {name}: {exc}", reason="lane") from exc
        try:
            st = _own_private_file(fd)
            if st is None or st.st_size == 0:
                raise DecodeError(f"lane file {name} is not a private file of this user",
                                  reason="lane")
            return mmap.mmap(fd, st.st_size, mmap.MAP_SHARED, mmap.PROT_READ)
        finally:
            os.close(fd)


def sweep(directory: str = LANE_DIR) -> int:
    """Unlink this user's lane files whose process is gone; how many."""
    gone = 0
    try:
        names = os.listdir(directory)
    except OSError:
        return 0
    for name in names:
        m = re.match(r"^kcfed-lane-(\d{1,10})-[0-9a-f]{16}-", name)
        if m is None:
            continue
        pid = int(m.group(1))
        try:
            os.kill(pid, 0)
            continue  # alive (or not ours to signal: left alone)
        except ProcessLookupError:
            pass
        except PermissionError:
            continue
        path = os.path.join(directory, name)
        try:
            if os.lstat(path).st_uid == os.getuid():
                os.unlink(path)
                gone += 1
        except OSError:
            pass
    return gone


_swept = False
_swept_lock = threading.Lock()


def open_lane(directory: str = LANE_DIR) -> Lane | None:
    """A new :class:`Lane` in ``directory`` (closed at exit if not before), or ``None`` where
    it cannot hold one. The first call of a process also :func:`sweep`-s the directory."""
    global _swept
    try:
        if not os.path.isdir(directory):
            return None
        with _swept_lock:
            if not _swept:
                _swept = True
                sweep(directory)
        lane = Lane(directory)
    except OSError as exc:
        log.debug("no lane in %s: %r", directory, exc)
        return None
    atexit.register(lane.close)
    return lane
