"""The one module that owns msgpack: messages to bytes and back, arrays as raw bytes.

Frame layout (all integers little-endian)::

    offset  size  content
    0       4     magic b"KCF\\x01"  (frame format 1)
    4       4     H = length of the msgpack head
    8       H     msgpack head: the message as a map; each numpy array is replaced by
                  ExtType(1, msgpack [dtype, shape, offset, nbytes])
    8+H..   pad   zeros up to a 64-byte boundary (B = start of the tensor section)
    B+off   n     the raw bytes of each array, C order, each array 64-byte aligned

The frame ends with the last array's last byte (or the head, if there are no arrays): a frame
that is shorter or longer than its head says is refused (``length_mismatch``).

The message is a msgpack document; the arrays' bytes sit after it instead of inside it so that
encoding copies each array once and decoding copies nothing: a decoded array is a read-only
``np.frombuffer`` view of the received bytes (copy before writing into it). Nothing here ever
unpickles: dtypes come from an allow-list (:data:`~kcfed.protocol.messages.ALLOWED_DTYPES`),
object and structured dtypes are refused.

:func:`decode` raises a :class:`~kcfed.errors.ProtocolError` subclass whose ``reason`` is a stable
code (``too_large``, ``not_msgpack``, ``bad_array``, ``dtype``, ``length_mismatch``,
``unknown_kind``, ``version``, ``invalid_fields``) that peers count rejections by.
"""

from __future__ import annotations

import struct
from collections.abc import Callable, Mapping
from typing import Any

import msgpack
import numpy as np
import pydantic

from kcfed.buffers import buffer_owner, new_bytearray
from kcfed.errors import DecodeError, ValidationError, VersionError
from kcfed.protocol.messages import (
    ALLOWED_DTYPES,
    MAX_DIMS,
    MESSAGE_TYPES,
    PROTOCOL_VERSION,
)

MAGIC = b"KCF\x01"
ARRAY_EXT = 1
ALIGN = 64
DEFAULT_MAX_MESSAGE_BYTES = 512 * 1024 * 1024
"""Default size limit of one message (512 MiB); peers take ``max_message_bytes`` to change it."""
MAX_HEAD_BYTES = 16 * 1024 * 1024
_HEADER = struct.Struct("<4sI")

__all__ = [
    "DEFAULT_MAX_MESSAGE_BYTES",
    "MAGIC",
    "decode",
    "encode",
    "encode_parts",
    "encode_reserved",
    "join_parts",
    "peek_kind",
]


def _align(n: int) -> int:
    return (n + ALIGN - 1) // ALIGN * ALIGN


def _head(msg: pydantic.BaseModel) -> tuple[bytes, list[tuple[Any, np.ndarray, int]], int]:
    """The frame's header and msgpack head; each array as (the message's object, its C-ordered
    data, its offset in the tensor section); and the section's end (before alignment)."""
    arrays: list[tuple[Any, np.ndarray, int]] = []
    cursor = 0
    end = 0

    def default(obj: Any) -> Any:
        nonlocal cursor, end
        if isinstance(obj, np.ndarray):
            a = obj if obj.flags.c_contiguous else np.ascontiguousarray(obj).reshape(obj.shape)
            if a.dtype.str not in ALLOWED_DTYPES:
                raise TypeError(f"dtype {a.dtype.str} cannot be sent")
            off = cursor
            end = cursor + a.nbytes
            cursor = _align(end)
            arrays.append((obj, a, off))
            meta = msgpack.packb([a.dtype.str, list(a.shape), off, a.nbytes], use_bin_type=True)
            return msgpack.ExtType(ARRAY_EXT, meta)
        if isinstance(obj, np.generic):
            return obj.item()
        raise TypeError(f"cannot encode {type(obj).__name__}")

    head = msgpack.packb(_plain(msg), use_bin_type=True, default=default)
    return _HEADER.pack(MAGIC, len(head)) + head, arrays, end


def encode(msg: pydantic.BaseModel) -> bytes:
    """Encode a message to one frame; each array is copied once into the result.

    The frame is assembled by one ``bytes.join`` over the pieces of :func:`encode_parts` (the
    header, the head, the padding and the arrays' own buffers): one allocation, one copy of each
    array, no zero-filling first (a ``bytearray`` of the frame's size, then copies into it, wrote
    every byte twice).
    """
    return join_parts(encode_parts(msg)[1])


def join_parts(parts: list[tuple[int, Chunk]]) -> bytes:
    """The frame whose pieces :func:`encode_parts` gave, in one ``bytes``."""
    return b"".join(c if isinstance(c, (bytes, bytearray)) else c.reshape(-1).view(np.uint8).data
                    for _, c in parts)


Chunk = bytes | bytearray | np.ndarray


def _backing(a: np.ndarray) -> bytes | bytearray | None:
    """The ``bytes``/``bytearray`` holding exactly ``a``'s bytes in C order, if there is one."""
    root, _ = buffer_owner(a)
    if not isinstance(root, (bytes, bytearray)) or len(root) != a.nbytes:
        return None
    if not a.flags.c_contiguous:
        return None
    if np.frombuffer(root, np.uint8).ctypes.data != a.ctypes.data:
        return None
    return root


def encode_parts(msg: pydantic.BaseModel) -> tuple[int, list[tuple[int, Chunk]]]:
    """The frame :func:`encode` would build, as ``(size, [(offset, chunk), ...])``, uncopied.

    The chunks cover the frame in order: header and head, zero padding, and each array as the
    ``bytes``/``bytearray`` that holds exactly its bytes (an array from
    :func:`kcfed.buffers.empty_backed`, or one decoded alone from a frame), else the array itself
    (C-ordered). Writing every chunk at
    its offset into a buffer of ``size`` bytes gives ``encode(msg)`` bit for bit (tested): a
    transport writes them straight into shared memory, one copy instead of ``encode``'s join and
    then a copy of the frame.
    """
    head, arrays, end = _head(msg)
    parts: list[tuple[int, Chunk]] = [(0, head)]
    if not arrays:
        return len(head), parts
    base = _align(len(head))
    pos = len(head)
    for _, a, off in arrays:
        if not a.nbytes:
            continue
        start = base + off
        if start > pos:
            parts.append((pos, bytes(start - pos)))
        backing = _backing(a)
        parts.append((start, backing if backing is not None else a))
        pos = start + a.nbytes
    if base + end > pos:  # only zero-size arrays after the last bytes
        parts.append((pos, bytes(base + end - pos)))
    return base + end, parts


def encode_reserved(
    msg: pydantic.BaseModel, into: Callable[[int], memoryview | None] | None = None
) -> tuple[bytearray | memoryview, dict[int, np.ndarray]]:
    """Encode ``msg`` with its arrays' bytes left for the caller to write.

    Returns the frame and, for each array object of ``msg`` (by ``id``), a writable view of
    its place in the frame, of its dtype and shape. The arrays of ``msg`` only give their dtype
    and shape (their values are not read, so any array of the right kind, e.g. the one received,
    stands in); the caller must then write every view, e.g. ``np.subtract(new, old, out=view)``:
    computing a result straight into the frame saves an intermediate array and the copy of it
    into the frame. Everything else (header, head, padding) is written here; the frame is
    allocated without zero-filling it first (``PyByteArray_FromStringAndSize(NULL, n)``), so an
    unwritten view leaves the previous contents of that memory in the frame: fill them all.

    ``into``, if given, is asked for a writable buffer of the frame's size (a lane slot,
    :mod:`kcfed.protocol.lane`); when it gives one, the frame is built there and returned as
    that buffer, else in a new ``bytearray``.
    """
    head, arrays, end = _head(msg)
    base = _align(len(head))
    total = base + end if arrays else len(head)
    given = into(total) if into is not None else None
    frame: bytearray | memoryview = given if given is not None else new_bytearray(total)
    frame[: len(head)] = head
    views: dict[int, np.ndarray] = {}
    pos = len(head)
    for obj, a, off in arrays:
        if id(obj) in views:
            raise ValueError("encode_reserved needs each array of the message to be its own object")
        start = base + off
        if start > pos:
            frame[pos:start] = bytes(start - pos)  # the padding is zeros, as encode writes it
        views[id(obj)] = np.frombuffer(frame, dtype=a.dtype, count=a.size,
                                       offset=start).reshape(a.shape)
        pos = start + a.nbytes
    if total > pos:  # zero-size arrays after the last bytes
        frame[pos:total] = bytes(total - pos)
    return frame, views


def _plain(msg: pydantic.BaseModel) -> dict[str, Any]:
    # model_dump keeps numpy arrays as the same objects (no copy); nested models become dicts.
    return msg.model_dump(mode="python")


def peek_kind(data: bytes | bytearray | memoryview) -> str | None:
    """The ``kind`` of a frame without validating it (``None`` if it is not a frame)."""
    try:
        return str(decode_head(data).get("kind"))
    except Exception:
        return None


def decode_head(
    data: bytes | bytearray | memoryview, *, max_bytes: int = DEFAULT_MAX_MESSAGE_BYTES
) -> dict[str, Any]:
    """Decode a frame to its plain dict (arrays as read-only views), without pydantic."""
    n = len(data)
    if n > max_bytes:
        raise DecodeError(
            f"message of {n} bytes is over the limit of {max_bytes} bytes", reason="too_large"
        )
    if n < _HEADER.size:
        raise DecodeError(f"message of {n} bytes is too short to be a frame", reason="not_msgpack")
    magic, head_len = _HEADER.unpack_from(data, 0)
    if magic != MAGIC:
        raise DecodeError("not a kcfed msgpack frame (bad magic bytes)", reason="not_msgpack")
    if head_len > MAX_HEAD_BYTES or _HEADER.size + head_len > n:
        raise DecodeError(
            f"head length {head_len} does not fit in a {n}-byte message", reason="not_msgpack"
        )
    view = memoryview(data)
    base = _align(_HEADER.size + head_len)
    ends = [_HEADER.size + head_len]

    def ext_hook(code: int, payload: bytes) -> Any:
        if code != ARRAY_EXT:
            raise DecodeError(f"unknown msgpack extension type {code}", reason="bad_array")
        arr = _decode_array(payload, data, base, n)
        ends.append(base + int(arr.base_end))
        return arr.value

    try:
        obj = msgpack.unpackb(
            view[_HEADER.size : _HEADER.size + head_len],
            raw=False,
            use_list=True,
            strict_map_key=True,
            ext_hook=ext_hook,
        )
    except DecodeError:
        raise
    except Exception as exc:  # msgpack raises several unrelated exception types
        raise DecodeError(f"head is not valid msgpack: {exc}", reason="not_msgpack") from exc
    if not isinstance(obj, dict):
        raise DecodeError(
            f"head is a msgpack {type(obj).__name__}, not a map", reason="not_msgpack"
        )
    if max(ends) != n:
        raise DecodeError(
            f"frame is {n} bytes but its head and arrays account for {max(ends)}",
            reason="length_mismatch",
        )
    return obj


class _Decoded:
    __slots__ = ("base_end", "value")

    def __init__(self, value: np.ndarray, base_end: int) -> None:
        self.value = value
        self.base_end = base_end


def _decode_array(meta_bytes: bytes, data: Any, base: int, n: int) -> _Decoded:
    try:
        meta = msgpack.unpackb(meta_bytes, raw=False, use_list=True)
        dtype_str, shape, off, nbytes = meta
    except Exception as exc:
        raise DecodeError(f"array header is malformed: {exc}", reason="bad_array") from exc
    if not isinstance(dtype_str, str) or dtype_str not in ALLOWED_DTYPES:
        raise DecodeError(f"array dtype {dtype_str!r} is not allowed", reason="dtype")
    if (
        not isinstance(shape, list)
        or len(shape) > MAX_DIMS
        or not all(isinstance(d, int) and not isinstance(d, bool) and d >= 0 for d in shape)
    ):
        raise DecodeError(f"array shape {shape!r} is invalid", reason="bad_array")
    if not all(isinstance(v, int) and not isinstance(v, bool) and v >= 0 for v in (off, nbytes)):
        raise DecodeError("array offset and length must be non-negative ints", reason="bad_array")
    dtype = np.dtype(dtype_str)
    count = 1
    for d in shape:
        count *= d
    if count * dtype.itemsize != nbytes:
        raise DecodeError(
            f"array of shape {tuple(shape)} and dtype {dtype_str} needs"
            f" {count * dtype.itemsize} bytes, header says {nbytes}",
            reason="length_mismatch",
        )
    start = base + off
    if start + nbytes > n:
        raise DecodeError(
            f"array bytes [{start}, {start + nbytes}) run past the end of the {n}-byte message",
            reason="length_mismatch",
        )
    arr = (
        np.frombuffer(data, dtype=dtype, count=count, offset=start) if count else np.empty(0, dtype)
    )
    arr = arr.reshape(tuple(shape))
    if arr.flags.writeable:
        arr.flags.writeable = False
    return _Decoded(arr, off + nbytes)


def decode(
    data: bytes | bytearray | memoryview, *, max_bytes: int = DEFAULT_MAX_MESSAGE_BYTES,
    types: Mapping[str, type[pydantic.BaseModel]] = MESSAGE_TYPES,
) -> Any:
    """Decode and validate one frame into its message model (of ``types``, by ``kind``).

    Raises :class:`~kcfed.errors.DecodeError`, :class:`~kcfed.errors.VersionError` or
    :class:`~kcfed.errors.ValidationError`, each with a ``reason`` code.
    """
    obj = decode_head(data, max_bytes=max_bytes)
    kind = obj.get("kind")
    cls = types.get(kind) if isinstance(kind, str) else None
    if cls is None:
        raise ValidationError(f"unknown message kind {kind!r}", reason="unknown_kind")
    version = obj.get("protocol")
    if version != PROTOCOL_VERSION:
        raise VersionError(
            f"{kind} message speaks protocol version {version!r}; this peer speaks"
            f" {PROTOCOL_VERSION}",
            reason="version",
        )
    try:
        return cls.model_validate(obj)
    except pydantic.ValidationError as exc:
        problems = "; ".join(
            f"{'.'.join(str(p) for p in e['loc']) or '<root>'}: {e['msg']}"
            for e in exc.errors()[:5]
        )
        raise ValidationError(
            f"invalid {kind} message: {problems}", reason="invalid_fields"
        ) from exc
