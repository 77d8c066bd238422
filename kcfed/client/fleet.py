"""Several factories on one host: one warm parent forks one client process per data folder.

``kcfed-client --data f1 --data f2 ...`` (or :func:`run_fleet`) imports torch and kcfed once,
then ``fork``s one child per folder. Each child is a separate OS process with its own zenoh
session, its own data (the parent never reads a folder) and its own kept state, exactly as if it
had been started alone; only the start-up is shared (copy-on-write), which is what makes a
simulated federation of 16 factories ready in a few seconds instead of half a minute of 16
interpreters importing torch on 2 cores.

The children **take turns on the host's cores**: at most ``slots`` of them (by default one per
core) run ``fit`` or ``evaluate`` at a time; the others wait for a slot with their task in hand.
Sixteen 1-thread trainings time-sliced on 2 cores were 15 % slower per round than two at a time
(each switch leaves the next process a cold cache; ``bench/RESULTS.md``). A slot is an ``flock``
on one of ``slots`` files the parent creates, so a child that dies holding one (even by SIGKILL)
gives it back: the kernel drops its locks.

The parent forwards SIGTERM/SIGINT to its children, and each child asks the kernel to send it
SIGTERM when the parent dies (``PR_SET_PDEATHSIG``), so stopping the parent by its PID stops the
fleet: once every child is gone :func:`run_fleet` raises
:class:`~kcfed.cli.common.Interrupted` with the signal (``kcfed-client`` exits 143 for SIGTERM,
130 for SIGINT). The parent's exit status is 0 when every child's was. Linux only (``fork``).
"""

from __future__ import annotations

import ctypes
import fcntl
import logging
import os
import select
import shutil
import signal
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

log = logging.getLogger(__name__)

STOP_GRACE_S = 15
"""Seconds a fleet's clients get to end after the SIGTERM it forwards; then they are killed."""

__all__ = ["Prefetch", "Slots", "TakingTurns", "default_slots", "run_fleet"]

_PR_SET_PDEATHSIG = 1


def default_slots() -> int:
    """The cores this process may run on (one 1-thread training each)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


class Slots:
    """``n`` slots shared by forked processes: ``flock``-ed files in one folder.

    :meth:`hold` is a context manager that takes whichever slot is free first. A caller tries
    each slot without blocking; if none is free it queues on one more lock file, and the one
    waiter at the head of that queue waits for a release, then tries all ``n`` slots again, and
    passes the head on once it has one. A holder that lets go writes a byte into a FIFO in the
    folder, which wakes the head at once (``select``); a holder that died without a word (its
    lock is released by the kernel) is noticed by the head's own look every
    :data:`_POLL_MAX` seconds. So a slot never stays idle while anyone waits for another (a
    waiter tied to one slot could leave a core idle behind an uneven queue), no slot can leak,
    and nobody spins (a head that polls every 0.5-2 ms takes about 6 % off a 16-client training
    round on 2 cores).
    """

    def __init__(self, folder: str | Path, n: int) -> None:
        if n < 1:
            raise ValueError(f"slots must be >= 1, got {n}")
        self.folder, self.n = Path(folder), int(n)
        self._paths = [self.folder / f"slot-{i}.lock" for i in range(self.n)]
        self._queue = self.folder / "queue.lock"
        for p in [*self._paths, self._queue]:
            p.touch()
        fifo = self.folder / "released.fifo"
        try:
            os.mkfifo(fifo, 0o600)
        except FileExistsError:
            pass
        # read and write ends in one descriptor (Linux opens a FIFO O_RDWR without waiting for
        # a peer); non-blocking: a release never waits, a wake-up reads what is there
        self._fifo = os.open(fifo, os.O_RDWR | os.O_NONBLOCK)

    def hold(self) -> _Held:
        return _Held(self)

    def close(self) -> None:
        """Close this process's end of the FIFO (the slots stay usable by the others)."""
        if self._fifo >= 0:
            os.close(self._fifo)
            self._fifo = -1

    def _try(self, fds: list[int]) -> int | None:
        """The first of ``fds`` (one per slot) that could be locked, or ``None``."""
        for fd in fds:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                return fd
            except BlockingIOError:
                continue
        return None

    def _released(self) -> None:
        """Tell the head waiter a slot was let go."""
        try:
            os.write(self._fifo, b"r")
        except (BlockingIOError, OSError):  # full of unread news: a wake-up is pending anyway
            pass

    def _wait(self, timeout: float) -> None:
        """Until a release is told, or ``timeout`` seconds; the news is read up."""
        select.select([self._fifo], [], [], timeout)
        try:
            while os.read(self._fifo, 4096):
                pass
        except BlockingIOError:
            pass

    def _acquire(self) -> int:
        fds = [os.open(p, os.O_RDWR) for p in self._paths]
        got: int | None = None
        try:
            got = self._try(fds)
            if got is None:
                queue = os.open(self._queue, os.O_RDWR)
                try:
                    fcntl.flock(queue, fcntl.LOCK_EX)  # wait to be the head of the queue
                    while (got := self._try(fds)) is None:
                        self._wait(_POLL_MAX)
                finally:
                    os.close(queue)  # the next waiter becomes the head
            return got
        finally:
            for fd in fds:
                if fd != got:
                    os.close(fd)


_POLL_MAX = 0.05
"""The head waiter's own look at the slots, for a holder that died without telling."""


class _Held:
    def __init__(self, slots: Slots) -> None:
        self.slots, self.fd = slots, -1

    def __enter__(self) -> _Held:
        self.fd = self.slots._acquire()
        return self

    def __exit__(self, *exc: object) -> None:
        if self.fd >= 0:
            os.close(self.fd)  # closing the only descriptor drops the lock
            self.fd = -1
            self.slots._released()


class TakingTurns:
    """A client whose ``fit`` and ``evaluate`` run while holding one of the fleet's slots.

    Everything else (``get_parameters``, attributes) goes straight to the wrapped client.
    """

    def __init__(self, client: Any, slots: Slots) -> None:
        self._client, self._slots = client, slots

    def fit(self, parameters: Any, config: Any) -> Any:
        with self._slots.hold():
            return self._client.fit(parameters, config)

    def evaluate(self, parameters: Any, config: Any) -> Any:
        with self._slots.hold():
            return self._client.evaluate(parameters, config)

    def __getattr__(self, name: str) -> Any:
        if name.startswith("_"):  # never recurse through a half-built instance (copy, pickle)
            raise AttributeError(name)
        return getattr(self._client, name)


def _die_with_parent(parent: int) -> None:
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(_PR_SET_PDEATHSIG, signal.SIGTERM, 0, 0, 0)
    except (OSError, AttributeError):  # not Linux: the parent's signal forwarding still works
        pass
    if os.getppid() != parent:  # the parent died before prctl took effect
        os._exit(1)


class Prefetch:
    """Run ``prepare(folder)`` for each folder in a forked, lowest-priority process, meanwhile.

    A fleet's parent spends about a second warming torch up (:func:`kcfed.client.fault.warm_up`)
    on one core. ``with Prefetch(folders, prepare_cache_of):`` uses the other core to build the
    folders' image caches in that time (:func:`kcfed.data.cache.prepare_cache`), so the
    children forked afterwards find most of them ready. The process runs at ``nice`` 19: it
    only takes CPU that nothing else wants. Leaving the block stops it (SIGTERM by its PID, then
    SIGKILL after ``grace`` seconds): a child whose cache is not built yet builds it itself. An
    error in ``prepare`` is logged at DEBUG and the next folder goes on; the child meets the
    same error and reports it. Fork it before anything owns threads (before importing torch is
    best: the fork is cheaper). Not for ``--app`` clients: it knows only the default client's
    cache.
    """

    def __init__(
        self, folders: Sequence[str | Path], prepare: Callable[[Path], Any], grace: float = 5.0
    ) -> None:
        self.folders = [Path(f) for f in folders]
        self.prepare, self.grace = prepare, grace
        self.pid: int | None = None

    def __enter__(self) -> Prefetch:
        if self.folders and hasattr(os, "fork"):
            parent = os.getpid()
            sys.stdout.flush()
            sys.stderr.flush()
            pid = os.fork()
            if pid == 0:
                try:
                    self._run(parent)
                finally:
                    os._exit(0)
            self.pid = pid
        return self

    def _run(self, parent: int) -> None:
        def stop(signum: int, frame: Any) -> None:
            raise SystemExit(0)  # unwinds, so a half-written cache file is removed

        signal.signal(signal.SIGTERM, stop)
        signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C reaches the parent, which stops us
        _die_with_parent(parent)
        try:
            os.nice(19)
        except OSError:
            pass
        try:
            for folder in self.folders:
                try:
                    self.prepare(folder)
                except Exception:  # the child reports it properly
                    log.debug("prefetch of %s failed", folder, exc_info=True)
        except SystemExit:
            pass

    def __exit__(self, *exc: object) -> None:
        pid, self.pid = self.pid, None
        if pid is None:
            return
        try:
            os.kill(pid, signal.SIGTERM)
            deadline = time.monotonic() + self.grace
            while os.waitpid(pid, os.WNOHANG) == (0, 0):
                if time.monotonic() > deadline:
                    os.kill(pid, signal.SIGKILL)
                    os.waitpid(pid, 0)
                    break
                time.sleep(0.005)
        except (ProcessLookupError, ChildProcessError):
            pass


def _child(
    folder: Path,
    client_id: str,
    make_client: Callable[[Path], Any],
    run_kwargs: Mapping[str, Any],
    parent: int,
    slots: Slots | None,
) -> int:
    _die_with_parent(parent)
    signal.signal(signal.SIGINT, signal.SIG_DFL)
    import typer

    from kcfed.cli.common import interrupt_exit_code, terminate_as_interrupt

    terminate_as_interrupt()
    for h in logging.getLogger().handlers:
        h.setFormatter(logging.Formatter(
            f"%(asctime)s %(levelname)s [{client_id}] %(name)s: %(message)s"))
    from kcfed.client.app import run_client

    try:
        client = make_client(folder)
        if slots is not None:
            client = TakingTurns(client, slots)
        n = run_client(client, client_id=client_id, **run_kwargs)
        print(f"client {client_id}: federation finished after {n} tasks", flush=True)
        return 0
    except KeyboardInterrupt as exc:
        return interrupt_exit_code(exc)
    except SystemExit as exc:
        return exc.code if isinstance(exc.code, int) else 1
    except typer.Exit as exc:  # a CLI's usage error (a bad --app), said on stderr already
        return exc.exit_code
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
    slots: int | None = None,
) -> dict[str, int]:
    """Fork one client process per folder; wait for all; return ``{client id: exit status}``.

    ``make_client(folder)`` runs in the child (it loads that folder's data there) and returns a
    NumPyClient-shaped object, served with :func:`kcfed.client.app.run_client` and
    ``run_kwargs`` (connect, federation, join_timeout, ...). At most ``slots`` children run
    ``fit``/``evaluate`` at once (``None``: :func:`default_slots`, the cores; ``0``: no limit).
    Start nothing that owns threads (a zenoh session, a torch thread pool in use) in the parent
    before calling this. SIGTERM or SIGINT to the parent is passed on to every child as SIGTERM
    (a child still running :data:`STOP_GRACE_S` seconds later is killed); when the last is gone
    this raises :class:`~kcfed.cli.common.Interrupted` with that signal.
    """
    paths = [Path(f) for f in folders]
    if len(paths) != len(client_ids):
        raise ValueError(f"{len(paths)} folders but {len(client_ids)} client ids")
    if len(set(client_ids)) != len(client_ids):
        raise ValueError(f"client ids must be distinct: {list(client_ids)}")
    if not hasattr(os, "fork"):
        raise OSError("several --data folders in one command need os.fork (Linux)")
    n_slots = default_slots() if slots is None else int(slots)
    if n_slots < 0:
        raise ValueError(f"slots must be >= 0, got {slots}")
    slot_dir = tempfile.mkdtemp(prefix="kcfed-fleet-") if 0 < n_slots < len(paths) else None
    shared = Slots(slot_dir, n_slots) if slot_dir else None
    try:
        return _fork_all(paths, client_ids, make_client, dict(run_kwargs or {}), shared)
    finally:
        if slot_dir:
            shutil.rmtree(slot_dir, ignore_errors=True)


def _fork_all(
    folders: Sequence[Path],
    client_ids: Sequence[str],
    make_client: Callable[[Path], Any],
    run_kwargs: Mapping[str, Any],
    shared: Slots | None,
) -> dict[str, int]:
    parent = os.getpid()
    children: dict[int, str] = {}
    sys.stdout.flush()
    sys.stderr.flush()
    for folder, cid in zip(folders, client_ids, strict=True):
        pid = os.fork()
        if pid == 0:
            code = 1
            try:
                code = _child(folder, cid, make_client, run_kwargs, parent, shared)
            finally:
                sys.stdout.flush()
                sys.stderr.flush()
                os._exit(code)
        children[pid] = cid

    stopped_by: list[int] = []

    def kill_rest() -> None:
        # a child that has not ended STOP_GRACE_S after the forwarded SIGTERM (one stuck where
        # no Python signal handler runs) is killed, so stopping a fleet is always bounded
        for pid, cid in list(children.items()):
            log.warning("client %s (pid %d) still running %d s after SIGTERM: killing it",
                        cid, pid, STOP_GRACE_S)
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass

    def forward(signum: int, frame: Any) -> None:
        if not stopped_by:
            killer.start()
        stopped_by.append(signum)
        for pid in list(children):
            try:
                os.kill(pid, signal.SIGTERM)
            except ProcessLookupError:
                pass

    killer = threading.Timer(STOP_GRACE_S, kill_rest)  # started once the children are forked
    killer.daemon = True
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
            gone = children.pop(pid, None)
            if gone is not None:
                status[gone] = os.waitstatus_to_exitcode(st)
    finally:
        killer.cancel()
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
    if stopped_by:
        from kcfed.cli.common import Interrupted

        raise Interrupted(stopped_by[0])
    return status
