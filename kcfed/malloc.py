"""Keep large freed buffers in the process instead of handing them back to the kernel.

A round moves model-sized buffers: each received frame, the client's writable copy, its delta
and its encoded reply, the server's copy of each reply. glibc's ``malloc`` serves a request over
its mmap threshold (128 KiB at first, raised up to 32 MiB as large blocks are freed) with a fresh
``mmap`` and returns it with ``munmap`` when freed, and it trims the top of its heap once more
than twice that threshold is free. Either way the next model-sized buffer comes back as new pages
that the kernel must fault in and zero, one 4 KiB page at a time. Measured on loopback with 16
echo clients (``bench/RESULTS.md``, "The malloc setting"), a 2.5 MB round spends 57.5 ms of
system CPU with glibc's defaults and 8.2 ms tuned, and its period drops from 90 to 69 ms.

:func:`tune` sets both thresholds once (``mallopt``) so that buffers up to
:data:`MMAP_THRESHOLD` come from the heap and up to :data:`TRIM_THRESHOLD` of free heap stays
mapped for the next round: the process keeps its per-round working set resident (it would
allocate it again within a second) rather than returning and re-faulting it. Like the ``jemalloc``
or ``tcmalloc`` that PyTorch users preload for the same reason, this only changes when memory goes
back to the kernel, not what is allocated. It is a no-op where the C library is not glibc, and
``KCFED_MALLOC_TUNE=0`` turns it off (the server and client entry points call it).
"""

from __future__ import annotations

import ctypes
import logging
import os
import platform
import threading

log = logging.getLogger(__name__)

__all__ = ["MMAP_THRESHOLD", "TRIM_THRESHOLD", "tune"]

MMAP_THRESHOLD = 256 << 20
"""Requests below this come from malloc's heap (glibc ``M_MMAP_THRESHOLD``)."""
TRIM_THRESHOLD = 512 << 20
"""Free heap above this at its top goes back to the kernel (glibc ``M_TRIM_THRESHOLD``)."""

_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3
_lock = threading.Lock()
_done: bool | None = None


def tune() -> bool:
    """Set glibc's mmap and trim thresholds once per process; whether they are in effect.

    Idempotent and thread-safe; a forked child inherits the setting. Returns ``False`` (and
    changes nothing) off glibc or with ``KCFED_MALLOC_TUNE=0``.
    """
    global _done
    with _lock:
        if _done is not None:
            return _done
        _done = False
        if os.environ.get("KCFED_MALLOC_TUNE", "1").strip().lower() in ("0", "false", "no", "off"):
            log.debug("malloc tuning turned off by KCFED_MALLOC_TUNE")
            return False
        if platform.system() != "Linux" or platform.libc_ver()[0] != "glibc":
            return False
        try:
            mallopt = ctypes.CDLL(None).mallopt
            mallopt.argtypes = (ctypes.c_int, ctypes.c_int)
            mallopt.restype = ctypes.c_int
            ok = bool(mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD))
            ok = bool(mallopt(_M_TRIM_THRESHOLD, TRIM_THRESHOLD)) and ok
        except (OSError, AttributeError) as exc:
            log.debug("mallopt unavailable: %r", exc)
            return False
        _done = ok
        log.debug("malloc thresholds: mmap %d, trim %d (%s)", MMAP_THRESHOLD, TRIM_THRESHOLD,
                  "set" if ok else "refused")
        return ok
