"""Several factories on one host: one warm parent forks one client process per data folder.

``kcfed-client --data f1 --data f2 ...`` (or :func:`run_fleet`) imports torch and kcfed once,
then ``fork``s one child per folder. Each child is a separate OS process with its own zenoh
session, its own data (the parent never reads a folder) and its own kept state, exactly as if it
had been started alone; only the start-up is shared (copy-on-write), which is what makes a
simulated federation of 16 factories ready in a few seconds instead of half a minute of 16
interpreters importing torch on 2 cores.

The parent forwards SIGTERM/SIGINT to its children, and each child asks the kernel to send it
SIGTERM when the parent dies (``PR_SET_PDEATHSIG``), so stopping the parent by its PID stops the
fleet. The parent's exit status is 0 when every child's was. Linux only (``fork``).
"""

from __future__ import annotations

import ctypes
import logging
import os
import signal
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

log = logging.getLogger(__name__)

__all__ = ["run_fleet"]

_PR_SET_PDEATHSIG = 1


def _die_with_parent(parent: int) -> None:
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(_PR_SET_PDEATHSIG, signal.SIGTERM, 0, 0, 0)
    except (OSError, AttributeError):  # not Linux: the parent's signal forwarding still works
        pass
    if os.getppid() != parent:  # the parent died before prctl took effect
        os._exit(1)


def _child(
    folder: Path,
    client_id: str,
    make_client: Callable[[Path], Any],
    run_kwargs: Mapping[str, Any],
    parent: int,
) -> int:
    _die_with_parent(parent)
    signal.signal(signal.SIGINT, signal.SIG_DFL)
    from kcfed.cli_common import terminate_as_interrupt

    terminate_as_interrupt()
    for h in logging.getLogger().handlers:
        h.setFormatter(logging.Formatter(
            f"%(asctime)s %(levelname)s [{client_id}] %(name)s: %(message)s"))
    from kcfed.client.app import run_client

    try:
        client = make_client(folder)
        n = run_client(client, client_id=client_id, **run_kwargs)
        print(f"client {client_id}: federation finished after {n} tasks", flush=True)
        return 0
    except KeyboardInterrupt:
        return 130
    except SystemExit as exc:
        return exc.code if isinstance(exc.code, int) else 1
    except BaseException as exc:  # report and exit non-zero, never return into the parent's code
        print(f"client {client_id}: {type(exc).__name__}: {exc}", file=sys.stderr, flush=True)
        log.debug("client %s failed", client_id, exc_info=True)
        return 1


def run_fleet(
    folders: Sequence[str | Path],
    client_ids: Sequence[str],
    make_client: Callable[[Path], Any],
    *,
    run_kwargs: Mapping[str, Any] | None = None,
) -> dict[str, int]:
    """Fork one client process per folder; wait for all; return ``{client id: exit status}``.

    ``make_client(folder)`` runs in the child (it loads that folder's data there) and returns a
    NumPyClient-shaped object, served with :func:`kcfed.client.app.run_client` and
    ``run_kwargs`` (connect, federation, join_timeout, ...). Start nothing that owns threads (a
    zenoh session, a torch thread pool in use) in the parent before calling this.
    """
    folders = [Path(f) for f in folders]
    if len(folders) != len(client_ids):
        raise ValueError(f"{len(folders)} folders but {len(client_ids)} client ids")
    if len(set(client_ids)) != len(client_ids):
        raise ValueError(f"client ids must be distinct: {list(client_ids)}")
    if not hasattr(os, "fork"):
        raise OSError("several --data folders in one command need os.fork (Linux)")
    parent = os.getpid()
    children: dict[int, str] = {}
    sys.stdout.flush()
    sys.stderr.flush()
    for folder, cid in zip(folders, client_ids, strict=True):
        pid = os.fork()
        if pid == 0:
            code = 1
            try:
                code = _child(folder, cid, make_client, dict(run_kwargs or {}), parent)
            finally:
                sys.stdout.flush()
                sys.stderr.flush()
                os._exit(code)
        children[pid] = cid

    def forward(signum: int, frame: Any) -> None:
        for pid in list(children):
            try:
                os.kill(pid, signal.SIGTERM)
            except ProcessLookupError:
                pass

    old = {s: signal.signal(s, forward) for s in (signal.SIGTERM, signal.SIGINT)}
    status: dict[str, int] = {}
    try:
        while children:
            try:
                pid, st = os.wait()
            except ChildProcessError:
                break
            except InterruptedError:
                continue
            cid = children.pop(pid, None)
            if cid is not None:
                status[cid] = os.waitstatus_to_exitcode(st)
    finally:
        for s, h in old.items():
            signal.signal(s, h)
        deadline = time.monotonic() + 5
        for pid in list(children):  # only on an exception in the loop above
            try:
                os.kill(pid, signal.SIGTERM)
                while time.monotonic() < deadline and os.waitpid(pid, os.WNOHANG) == (0, 0):
                    time.sleep(0.05)
            except (ProcessLookupError, ChildProcessError):
                pass
    return status
