"""Named arrays and their memory: the :data:`Arrays` type, arrays over a ``bytearray`` of exactly
their bytes, and who owns an array's memory.

numpy only. The codec (:mod:`kcfed.protocol.codec`) hands a ``bytearray``-backed array to zenoh
as it is, so a result computed into one (the server's new parameters, by
:mod:`kcfed.server.strategy.fused`) reaches shared memory in one copy, not two; and an array
whose memory is a ``bytes`` object (one decoded from a received frame) can never change.
"""

from __future__ import annotations

import ctypes
from typing import Any

import numpy as np

__all__ = ["Arrays", "buffer_owner", "empty_backed", "new_bytearray"]

Arrays = dict[str, np.ndarray]
"""Named arrays, a model's ``state_dict``: what clients and the server exchange and store."""

_new_bytearray = ctypes.pythonapi.PyByteArray_FromStringAndSize
_new_bytearray.restype = ctypes.py_object
_new_bytearray.argtypes = [ctypes.c_void_p, ctypes.c_ssize_t]


def new_bytearray(size: int) -> bytearray:
    """A ``bytearray`` of ``size`` bytes, not zero-filled (``PyByteArray_FromStringAndSize(NULL,
    size)``): its contents are whatever that memory held. Write every byte before reading."""
    out: bytearray = _new_bytearray(None, size)
    return out


def empty_backed(shape: tuple[int, ...], dtype: Any) -> np.ndarray:
    """An uninitialised, writable C-ordered array whose memory is a ``bytearray`` of exactly its
    bytes. :func:`kcfed.protocol.codec.encode_parts` hands such an array's ``bytearray`` over as
    it is, so a result computed into one reaches zenoh's shared memory in one copy, not two. Fill
    every element before use."""
    dt = np.dtype(dtype)
    count = 1
    for d in shape:
        count *= int(d)
    if count == 0:
        return np.empty(shape, dt)
    return np.frombuffer(new_bytearray(count * dt.itemsize), dtype=dt).reshape(shape)


def buffer_owner(a: np.ndarray) -> tuple[Any, bool]:
    """The object that owns ``a``'s memory, down the chain of its bases (through the
    ``memoryview`` numpy keeps of a ``bytes``/``bytearray``), and whether ``a`` and every array
    on the way are read-only."""
    root: Any = a
    readonly = True
    while isinstance(root, np.ndarray):
        readonly = readonly and not root.flags.writeable
        root = root.base
    if isinstance(root, memoryview):
        readonly = readonly and root.readonly
        root = root.obj
    return root, readonly
