"""Imports that print below ``sys.stdout``/``sys.stderr`` (pybullet's build banner), silenced.

pybullet's C extension prints ``pybullet build time: ...`` to the process's stderr when it is
first imported, where ``contextlib.redirect_stderr`` cannot catch it. :func:`c_output_to_null`
points file descriptors 1 and 2 at ``/dev/null`` for the duration of a block, flushing C's
buffers before it gives them back (into a pipe C buffers stdout and would print it later).
Python exceptions raised in the block are raised as usual.
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import sys
from collections.abc import Iterator

__all__ = ["c_output_to_null"]


def _flush_c_stdio() -> None:
    with contextlib.suppress(OSError, AttributeError):
        ctypes.CDLL(None).fflush(None)


@contextlib.contextmanager
def c_output_to_null() -> Iterator[None]:
    """Send what C code writes to stdout and stderr inside the block to ``/dev/null``."""
    saved: dict[int, int] = {}
    try:
        for stream in (sys.stdout, sys.stderr):
            with contextlib.suppress(AttributeError, ValueError, OSError):
                stream.flush()
        for fd in (1, 2):
            with contextlib.suppress(OSError):
                saved[fd] = os.dup(fd)
        null = os.open(os.devnull, os.O_WRONLY)
        try:
            for fd in saved:
                os.dup2(null, fd)
        finally:
            os.close(null)
        yield
    finally:
        _flush_c_stdio()
        for fd, copy in saved.items():
            os.dup2(copy, fd)
            os.close(copy)
