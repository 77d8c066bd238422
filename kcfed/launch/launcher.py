"""The federation launcher: a server and one client process per factory, on loopback.

Every process is a real OS process running the same CLIs a user runs (``kcfed-server``,
``kcfed-client``) and talking over zenoh on ``127.0.0.1`` at a port chosen at run time, with
multicast scouting off. Every wait is bounded and every process is ended by its PID, never by
name. The demo, the experiments and the tests all use this module, so process management is
written once.

Python::

    with Federation(workdir) as fed:
        fed.start_server(strategy="fedavg", rounds=5, min_clients=2)
        for folder in factories:
            fed.start_client(folder.name, data=folder)
        fed.wait_server(timeout=600)
"""

from __future__ import annotations

import contextlib
import logging
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO

from kcfed.errors import KcfedError

log = logging.getLogger(__name__)

__all__ = ["Federation", "LaunchError", "Proc", "free_port"]


class LaunchError(KcfedError):
    """A process of the federation failed or did not finish in time."""


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def server_argv(
    endpoint_flags: Sequence[str],
    *,
    federation: str,
    strategy: str,
    rounds: int,
    min_clients: int,
    state: Path,
    round_timeout: float,
    join_timeout: float,
    extra: Sequence[str] = (),
) -> list[str]:
    """The ``python`` arguments of a ``kcfed-server`` run (``endpoint_flags``: where it listens
    or connects)."""
    return [
        "-m", "kcfed.server.cli",
        "--strategy", strategy,
        "--rounds", str(rounds),
        "--min-clients", str(min_clients),
        *endpoint_flags,
        "--federation", federation,
        "--state", str(state),
        "--round-timeout", str(round_timeout),
        "--join-timeout", str(join_timeout),
        "--no-progress",
        *extra,
    ]  # fmt: skip


def client_argv(
    cid: str,
    connect: str,
    *,
    federation: str,
    data: str | Path | None = None,
    app: str | None = None,
    join_timeout: float = 60.0,
    extra: Sequence[str] = (),
) -> list[str]:
    """The ``python`` arguments of ``kcfed-client --id cid`` connecting to ``connect``."""
    args = [
        "-m", "kcfed.client.cli",
        "--id", cid,
        "--connect", connect,
        "--federation", federation,
        "--join-timeout", str(join_timeout),
    ]  # fmt: skip
    if data is not None:
        args += ["--data", str(Path(data).resolve())]
    if app is not None:
        args += ["--app", app]
    return [*args, *extra]


@dataclass
class Proc:
    """One child process and its log file."""

    name: str
    popen: subprocess.Popen[bytes]
    log_path: Path
    _log: IO[bytes] | None = field(default=None, repr=False)

    @property
    def pid(self) -> int:
        return self.popen.pid

    def alive(self) -> bool:
        return self.popen.poll() is None

    def signal(self, sig: int) -> None:
        """Send ``sig`` to this process (by PID)."""
        if self.alive():
            os.kill(self.pid, sig)

    def wait(self, timeout: float) -> int:
        """Wait for the exit code; raise :class:`LaunchError` after ``timeout`` seconds."""
        try:
            return self.popen.wait(timeout=timeout)
        except subprocess.TimeoutExpired as exc:
            raise LaunchError(
                f"{self.name} (pid {self.pid}) still running after {timeout:g} s"
            ) from exc

    def stop(self, grace: float = 5.0) -> int | None:
        """SIGTERM, then SIGKILL after ``grace`` seconds; returns the exit code."""
        if self.alive():
            with contextlib.suppress(ProcessLookupError):
                os.kill(self.pid, signal.SIGCONT)  # a frozen process cannot handle SIGTERM
                os.kill(self.pid, signal.SIGTERM)
            try:
                self.popen.wait(timeout=grace)
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError):
                    os.kill(self.pid, signal.SIGKILL)
                self.popen.wait(timeout=grace)
        if self._log is not None:
            self._log.close()
            self._log = None
        return self.popen.returncode

    def output(self) -> str:
        """What the process wrote so far (stdout and stderr)."""
        try:
            return self.log_path.read_text(errors="replace")
        except OSError:
            return ""


class Federation:
    """Start and stop the processes of one federation on loopback.

    Args:
        workdir: where the logs (``logs/<name>.log``) and, by default, the server state go.
        port: the server's TCP port on 127.0.0.1 (default: a free one).
        federation: the federation name (key prefix).
    """

    def __init__(
        self,
        workdir: str | Path,
        *,
        port: int | None = None,
        federation: str = "default",
        env: dict[str, str] | None = None,
        python: str = sys.executable,
    ) -> None:
        self.workdir = Path(workdir).resolve()  # children run in it: keep paths absolute
        self.logs = self.workdir / "logs"
        self.logs.mkdir(parents=True, exist_ok=True)
        self.port = port or free_port()
        self.federation = federation
        self.python = python
        self.env = {
            **os.environ,
            "PYTHONUNBUFFERED": "1",
            "OMP_NUM_THREADS": "1",
            "MKL_NUM_THREADS": "1",
            **(env or {}),
        }
        self.procs: dict[str, Proc] = {}
        self.server: Proc | None = None
        self._server_names: set[str] = set()

    @property
    def endpoint(self) -> str:
        return f"tcp/127.0.0.1:{self.port}"

    def spawn(self, name: str, args: Sequence[str], *, wrap: Sequence[str] = ()) -> Proc:
        """Start ``python args...`` with its output in ``logs/<name>.log`` (``wrap``: a command
        that execs the rest, e.g. ``ip netns exec NS``, so the PID stays Python's)."""
        if name in self.procs and self.procs[name].alive():
            raise LaunchError(f"a process named {name!r} is already running")
        path = self.logs / f"{name}.log"
        fh = open(path, "ab")  # closed by Proc.stop
        popen = subprocess.Popen(
            [*wrap, self.python, *args],
            stdout=fh,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            env=self.env,
            cwd=self.workdir,
        )
        proc = Proc(name, popen, path, fh)
        self.procs[name] = proc
        log.debug("started %s (pid %d): %s", name, proc.pid, " ".join(args))
        return proc

    def start_server(
        self,
        *,
        strategy: str = "fedavg",
        rounds: int = 5,
        min_clients: int = 2,
        state: str | Path | None = None,
        round_timeout: float = 120.0,
        join_timeout: float = 120.0,
        extra: Sequence[str] = (),
        name: str = "server",
    ) -> Proc:
        """Start ``kcfed-server`` listening on this federation's endpoint."""
        state = Path(state).resolve() if state is not None else self.workdir / "server-state"
        args = server_argv(
            ["--listen", self.endpoint], federation=self.federation, strategy=strategy,
            rounds=rounds, min_clients=min_clients, state=state, round_timeout=round_timeout,
            join_timeout=join_timeout, extra=extra,
        )
        self.server = self.spawn(name, args)
        self._server_names.add(name)
        return self.server

    def start_client(
        self,
        name: str,
        *,
        data: str | Path | None = None,
        app: str | None = None,
        join_timeout: float = 60.0,
        extra: Sequence[str] = (),
    ) -> Proc:
        """Start ``kcfed-client --id name`` for a data folder (or a user's ``--app``)."""
        args = client_argv(name, self.endpoint, federation=self.federation, data=data, app=app,
                           join_timeout=join_timeout, extra=extra)
        return self.spawn(name, args)

    def start_fleet(
        self,
        folders: Sequence[str | Path],
        *,
        ids: Sequence[str] | None = None,
        join_timeout: float = 60.0,
        extra: Sequence[str] = (),
        name: str = "fleet",
    ) -> Proc:
        """Start one ``kcfed-client --data f1 --data f2 ...``: a warm parent that forks one
        client process per folder (ids: the folder names unless given). Stopping this
        :class:`Proc` by its PID stops every client of the fleet."""
        paths = [Path(f).resolve() for f in folders]
        ids = list(ids) if ids is not None else [f.name for f in paths]
        args = [
            "-m", "kcfed.client.cli",
            "--connect", self.endpoint,
            "--federation", self.federation,
            "--join-timeout", str(join_timeout),
        ]  # fmt: skip
        for folder, cid in zip(paths, ids, strict=True):
            args += ["--data", str(folder), "--id", cid]
        return self.spawn(name, [*args, *extra])

    def clients(self) -> list[Proc]:
        """Every client process started (not the servers)."""
        return [p for n, p in self.procs.items() if n not in self._server_names]

    def wait_server(self, timeout: float) -> int:
        """Wait for the server to finish; a non-zero exit raises :class:`LaunchError`."""
        if self.server is None:
            raise LaunchError("no server was started")
        rc = self.server.wait(timeout)
        if rc != 0:
            tail = "\n".join(self.server.output().splitlines()[-15:])
            raise LaunchError(f"server exited with code {rc}:\n{tail}")
        return rc

    def wait_clients(self, timeout: float) -> dict[str, int | None]:
        """Wait (bounded, in total) for every client to exit; returns their exit codes."""
        deadline = time.monotonic() + timeout
        codes: dict[str, int | None] = {}
        for p in self.clients():
            left = max(0.0, deadline - time.monotonic())
            try:
                codes[p.name] = p.popen.wait(timeout=left)
            except subprocess.TimeoutExpired:
                codes[p.name] = None
        return codes

    def stop(self) -> None:
        """End every process it started, by PID (clients first, then the server)."""
        servers = [p for n, p in self.procs.items() if n in self._server_names]
        for p in [*self.clients(), *servers]:
            try:
                p.stop()
            except Exception as exc:  # keep stopping the others
                log.warning("could not stop %s (pid %d): %r", p.name, p.pid, exc)

    def __enter__(self) -> Federation:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()
